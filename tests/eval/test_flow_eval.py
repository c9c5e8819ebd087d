"""``kltnet eval-flow``'s evaluator: the dict it returns (values on known flows), and the command
end to end on a tiny dataset."""

import dataclasses
import json
import types

import cv2
import numpy as np
import pytest
import skimage.data

import data_gen
from kltnet_jax import cli
from kltnet_jax.eval import flow as fe
from kltnet_jax.models import CoarseFlowConfig, init_coarse_flow
from kltnet_jax.ops import to_gray
from kltnet_jax.train import save_params

METHODS = ("kltnet", "dis", "farneback")
EPE_KEYS = ("epe_all", "epe_corners", "epe_corners_median", "epe_quarter", "ms_per_pair")
SUMMARY_KEYS = {
    "epe_all",
    "epe_corners",
    "epe_corners_median",
    "corners_within_1px",
    "epe_quarter",
    "ms_per_pair",
    "per_pair",
}
GRID = CoarseFlowConfig().downsample


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("flow_eval_data")
    data_gen.write_dataset(root, data_gen.preset("debug", sequences=2, frames=4), "debug")
    return root


def _pairs(rng):
    """Two 64x96 textured pairs with random GT; pair 1 has far fewer valid pixels than pair 0,
    so pooling over pixels differs from averaging the pairs."""
    img = skimage.data.camera()
    pairs = []
    for k, frac in enumerate((0.9, 0.2)):
        f0 = np.ascontiguousarray(np.repeat(img[100 * k : 100 * k + 64, 150:246, None], 3, axis=-1))
        gt = rng.normal(scale=2.0, size=(64, 96, 2)).astype(np.float32)
        valid = rng.random((64, 96)) < frac
        pairs.append(data_gen.FlowPair(f0, np.roll(f0, 1, axis=1), gt, valid))
    return pairs


def _blocks(a, g):
    h, w = a.shape[0] // g, a.shape[1] // g
    return a[: h * g, : w * g].reshape(h, g, w, g, *a.shape[2:])


def test_evaluate_pairs_values_on_known_outputs(rng):
    """ "exact" returns the GT, "zero" nothing, "coarse" a constant c on the 1/g grid (c * g px at
    full resolution): their EPEs follow from the GT alone, computed here with plain NumPy."""
    pairs = _pairs(rng)
    c = np.float32([0.5, -0.25])
    calls = {"exact": 0}

    def exact(f0, f1):
        calls["exact"] += 1
        return next(p.flow for p in pairs if p.frame0 is f0), 1

    methods = {
        "exact": exact,
        "zero": lambda f0, f1: (np.zeros((*f0.shape[:2], 2), np.float32), 1),
        "coarse": lambda f0, f1: (np.broadcast_to(c, (f0.shape[0] // GRID, f0.shape[1] // GRID, 2)).copy(), GRID),
    }
    corner_cfg = fe.CornerConfig(margin=4, min_distance=5.0)
    r = fe.evaluate_pairs(methods, pairs, corner_cfg, grid=GRID)

    assert set(r) == {
        "size",
        "pairs",
        "valid_pixels",
        "corners",
        "max_gt_flow",
        "mean_gt_flow",
        "methods",
        "gt_quarter",
    }
    assert list(r["methods"]) == ["exact", "zero", "coarse"]
    assert all(set(m) == SUMMARY_KEYS for m in [*r["methods"].values(), r["gt_quarter"]])
    assert calls["exact"] == 3  # one untimed warm-up for the image size, then one call per pair
    mags = [np.linalg.norm(p.flow[p.valid], axis=-1) for p in pairs]
    cc = corner_cfg
    corners = [
        cv2.goodFeaturesToTrack(
            cv2.cvtColor(p.frame0, cv2.COLOR_RGB2GRAY),
            cc.max_corners,
            cc.quality,
            cc.min_distance,
            mask=np.pad(np.ones((56, 88), np.uint8), 4),
            blockSize=cc.block_size,
        )[:, 0]
        for p in pairs
    ]
    assert [len(q) for q in corners] == [len(fe.gftt_corners(to_gray(p.frame0, "uint8"), corner_cfg)) for p in pairs]
    at_corners = [(p.valid[q[:, 1].astype(int), q[:, 0].astype(int)], q.astype(int)) for p, q in zip(pairs, corners)]
    corner_mags = np.concatenate(
        [np.linalg.norm(p.flow[q[ok, 1], q[ok, 0]], axis=-1) for p, (ok, q) in zip(pairs, at_corners)]
    )
    assert r["size"] == [64, 96] and r["pairs"] == 2
    assert r["valid_pixels"] == sum(p.valid.sum() for p in pairs)
    assert r["corners"] == len(corner_mags) > 10
    assert r["max_gt_flow"] == pytest.approx(max(m.max() for m in mags))
    pooled = np.concatenate(mags).mean()
    assert r["mean_gt_flow"] == pytest.approx(pooled)
    assert abs(pooled - np.mean([m.mean() for m in mags])) > 1e-3  # pooling is not the pair average

    ex, zero, coarse = (r["methods"][k] for k in ("exact", "zero", "coarse"))
    assert ex["epe_all"] == ex["epe_corners"] == ex["epe_quarter"] == 0 and ex["corners_within_1px"] == 1
    assert zero["epe_all"] == pytest.approx(pooled)
    assert zero["epe_corners"] == pytest.approx(corner_mags.mean())
    assert zero["epe_corners_median"] == pytest.approx(np.median(corner_mags))
    assert zero["corners_within_1px"] == pytest.approx(np.mean(corner_mags < 1))
    assert [pp["epe_all"] for pp in zero["per_pair"]] == pytest.approx([m.mean() for m in mags])
    # The 1/g grid: blocks valid when all their pixels are, GT block mean in 1/g px, error times g.
    q_err = []
    for p in pairs:
        ok = _blocks(p.valid, GRID).all(axis=(1, 3))
        gq = _blocks(p.flow, GRID).mean(axis=(1, 3)) / GRID
        q_err.append(np.linalg.norm(c - gq[ok], axis=-1) * GRID)
    q_err = np.concatenate(q_err)
    assert q_err.size > 0
    assert coarse["epe_quarter"] == pytest.approx(q_err.mean())
    assert zero["epe_quarter"] == pytest.approx(
        np.mean(
            np.concatenate(
                [
                    np.linalg.norm(
                        _blocks(p.flow, GRID).mean(axis=(1, 3))[_blocks(p.valid, GRID).all(axis=(1, 3))], axis=-1
                    )
                    for p in pairs
                ]
            )
        )
    )
    full_err = np.concatenate([np.linalg.norm(c * GRID - p.flow[p.valid], axis=-1) for p in pairs])
    assert coarse["epe_all"] == pytest.approx(full_err.mean(), rel=1e-5)  # a constant upsamples to itself
    for m in (ex, zero, coarse):
        assert np.isfinite(m["ms_per_pair"]) and m["ms_per_pair"] >= 0
    assert np.isnan(r["gt_quarter"]["ms_per_pair"])  # not a method: not timed
    assert 0 <= r["gt_quarter"]["epe_all"] < zero["epe_all"]


def test_evaluate_pairs_on_no_pairs_gives_nan():
    r = fe.evaluate_pairs({"zero": lambda a, b: (np.zeros((*a.shape[:2], 2)), 1)}, [], fe.CornerConfig(), grid=GRID)
    assert r["pairs"] == 0 and r["size"] is None and np.isnan(r["mean_gt_flow"])
    assert all(np.isnan(v) for k, v in r["methods"]["zero"].items() if k != "per_pair")


def _zero_predictor(config):
    """A FlowPredictor stand-in that predicts zero flow on the model's 1/downsample grid."""

    def pair_flow(g0, g1):
        return np.zeros((g0.shape[0] // config.downsample, g0.shape[1] // config.downsample, 2), np.float32)

    def with_iterations(n):
        return _zero_predictor(dataclasses.replace(config, iterations=n))

    return types.SimpleNamespace(
        model=types.SimpleNamespace(config=config), pair_flow=pair_flow, with_iterations=with_iterations
    )


def test_evaluate_flow_returns_the_results_and_writes_nothing(tiny_dataset, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = fe.FlowEvalConfig(data=tiny_dataset, max_pairs=4, iterations=2)
    res = fe.evaluate_flow(cfg, predictor=_zero_predictor(CoarseFlowConfig()))
    assert list(tmp_path.iterdir()) == []  # no report written (cfg.out is relative to here)
    assert list(res) == ["config", "weights", "grid", "machine", "synthetic", "motorcycle"]
    assert res["config"]["data"] == str(tiny_dataset) and res["config"]["max_pairs"] == 4
    assert res["weights"] == {"source": "given", "path": "<FlowPredictor passed in>", "iterations": 2}
    assert res["grid"] == CoarseFlowConfig().downsample
    syn = res["synthetic"]
    n = data_gen.Dataset(tiny_dataset).num_flow_pairs
    assert syn["pair_indices"] == data_gen.select_pairs(n, 4) and syn["pairs"] == 4
    assert syn["size"] == [120, 160] and res["motorcycle"]["size"] == [496, 736]
    for part in ("synthetic", "motorcycle"):
        r = res[part]
        assert list(r["methods"]) == list(METHODS)
        # Zero flow's EPE is the mean GT magnitude, on every valid pixel.
        assert r["methods"]["kltnet"]["epe_all"] == pytest.approx(r["mean_gt_flow"])
        assert r["methods"]["dis"]["epe_all"] < r["mean_gt_flow"]
    # Plain values: NaN stays NaN (the report writer makes it null).
    assert np.isnan(syn["gt_quarter"]["ms_per_pair"])
    with pytest.raises(ValueError, match="no flow pairs"):
        fe.evaluate_flow(dataclasses.replace(cfg, max_pairs=0), predictor=_zero_predictor(CoarseFlowConfig()))


def test_cli_report_has_every_method_and_both_epe_kinds(tiny_dataset, tmp_path, key, capsys):
    """Through the command line, with a random CoarseFlowNet exported like trained weights."""
    _, params = init_coarse_flow(key, CoarseFlowConfig(), (64, 64))
    weights = tmp_path / "random.msgpack"
    save_params(weights, params, {"model_config": dataclasses.asdict(CoarseFlowConfig())})
    out = tmp_path / "report" / "flow.json"
    cli.main(
        [
            "eval-flow",
            "--data",
            str(tiny_dataset),
            "--weights",
            str(weights),
            "--max-pairs",
            "3",
            "--iterations",
            "3",
            "--out",
            str(out),
        ]
    )
    md = out.with_suffix(".md").read_text()
    assert capsys.readouterr().out == f"{md}\nwrote {out} and {out.with_suffix('.md')}\n"
    res = json.loads(out.read_text())
    assert res["weights"]["iterations"] == 3 and "3 update iterations" in md
    assert md.count("| synthetic |") == 4  # 3 methods + the block-averaged GT
    assert res["weights"]["source"] == "export"
    assert res["grid"] == 4 and "EPE 1/4 grid" in md
    assert res["synthetic"]["pairs"] == 3 and res["synthetic"]["size"] == [120, 160]
    assert res["motorcycle"]["size"] == [496, 736]
    for part in ("synthetic", "motorcycle"):
        assert res[part]["corners"] > 0
        for m in METHODS:
            entry = res[part]["methods"][m]
            for k in EPE_KEYS:
                assert entry[k] is not None and np.isfinite(entry[k]) and entry[k] >= 0, (part, m, k)
        floor = res[part]["gt_quarter"]
        assert all(np.isfinite(floor[k]) and floor[k] >= 0 for k in EPE_KEYS if k != "ms_per_pair")
        assert floor["ms_per_pair"] is None
    # The debug camera moves slowly (GT flow ~1 px): classical flow must be accurate there.
    assert res["synthetic"]["max_gt_flow"] < 5
    assert res["synthetic"]["methods"]["dis"]["epe_all"] < 1.0
