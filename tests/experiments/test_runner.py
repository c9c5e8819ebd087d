"""The ablation runner end to end on its smoke preset (what CI runs, ~3 minutes on 2 busy cores):
every artefact is written, a rerun skips finished rows and reuses finished trainings, and the
cached-flow tracking used by the runner is ``Tracker.track``."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from experiments import configs, run
from kltnet_jax.train import refiner as refiner_training

# The session's smoke run is built once per process: keep its users on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("smoke_ablation")

SMOKE_ROWS = ("R1", "R2", "R3", "R4", "R5", "R6", "KLT")


@pytest.fixture(scope="module")
def smoke_run(smoke_ablation):
    """The session's smoke run: read it, never write into it (other tests and the notebook read
    it; their row counts must not depend on which test ran first).  Tests that run rows take
    ``run_copy``."""
    return smoke_ablation


def _listing(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root`` with its size and (outside the generated data) its mtime."""
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = Path(d) / f
            st = p.lstat()
            rel = str(p.relative_to(root))
            # A rerun that has rows to run re-writes the data manifests with the same bytes.
            out[rel] = (st.st_size, 0 if rel.startswith("data" + os.sep) else st.st_mtime_ns)
    return out


@pytest.fixture
def run_copy(smoke_run, tmp_path):
    """A private copy of the smoke run for a test that runs rows.

    ``config.json`` names the data by absolute path, and a row's training directory is named by a
    hash of its config, data path included: ``main`` resolves the preset against the original
    directory (as the original run did) and writes into the copy.  The finished data is only read
    from the original.  At teardown the original must be as it was."""
    out = tmp_path / "run"
    shutil.copytree(smoke_run, out, symlinks=True)
    for link in (out / "train").glob("*/flow_cache"):  # point the copied links at the copy
        link.unlink()
        link.symlink_to((out / "cache" / "train_flow").absolute(), target_is_directory=True)
    before = _listing(smoke_run)
    real = configs.make_experiment

    def main(*argv: str) -> int:
        with pytest.MonkeyPatch.context() as m:
            m.setattr(run, "make_experiment", lambda preset, _out, **kw: real(preset, smoke_run, **kw))
            return run.main(["--preset", "smoke", "--out", str(out), *argv])

    yield SimpleNamespace(out=out, main=main, cfg=real("smoke", smoke_run))
    assert _listing(smoke_run) == before, "a test wrote into the shared smoke run"


def test_smoke_writes_every_artefact(smoke_run):
    out = smoke_run
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["preset"] == "smoke" and tuple(cfg["rows"]) == SMOKE_ROWS
    for name in SMOKE_ROWS:
        r = json.loads((out / "rows" / f"{name}.json").read_text())
        assert r["row"] == name
        assert {"tracking", "triangulation", "pnp"} <= set(r)
        assert r["tracking"]["n_tracks"] > 0 and r["triangulation"]["n"] > 0 and r["pnp"]["n"] > 0
        assert 0.0 <= r["tracking"]["prec@5px"] <= 1.0
        E = np.load(out / "rows" / f"{name}_errors.npy")
        assert E.shape == (r["eval_frames"] - 1, r["tracking"]["n_tracks"])
    # KLT predicts no weights: every proxy variant is the same estimate.
    klt = json.loads((out / "rows" / "KLT.json").read_text())
    assert klt["pnp"]["identity/rot_deg_median"] == klt["pnp"]["weighted_rej/rot_deg_median"]
    md = (out / "tables.md").read_text()
    for name in SMOKE_ROWS:
        assert f"| {name} |" in md
    for table in ("main", "baselines"):
        lines = (out / f"{table}.csv").read_text().strip().splitlines()
        assert len(lines) == 1 + sum(n in SMOKE_ROWS for n in configs.TABLES[table])
    for fig in ("precision_curve", "temporal_boxplot", "proxy_triangulation", "proxy_pnp"):
        png = out / "figures" / f"{fig}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Held-out data: the eval split is data_gen's eval preset (own seed salt, eval textures).
    ev = json.loads((out / "data" / "eval" / "manifest.json").read_text())
    tr = json.loads((out / "data" / "train" / "manifest.json").read_text())
    assert ev["config"]["sequence"]["scene"]["texture_split"] == "eval"
    assert ev["config"]["seed_salt"] != tr["config"]["seed_salt"]


def test_smoke_trainings_export_weights_and_metrics(smoke_run):
    """Every weight-supervision strategy the smoke rows train (R2-R6) exports its weights with the
    strategy, the matching W parameterisation and a median scale, and logs finite losses (the
    triangulation term only where the strategy has it)."""
    from kltnet_jax.train import read_metrics, read_params_metadata

    weights = {
        "fixed": "none",
        "nll_iso": "isotropic",
        "nll_aniso": "anisotropic",
        "tri_iso": "isotropic",
        "tri_aniso": "anisotropic",
    }
    seen = set()
    for wd in sorted((smoke_run / "train").iterdir()):
        if not (wd / "refiner.msgpack").exists():
            continue
        meta = read_params_metadata(wd / "refiner.msgpack")
        strategy = meta["strategy"]
        seen.add(strategy)
        assert meta["model_config"]["weights"] == weights[strategy] and meta["median_scale"] > 0
        lines = read_metrics(wd)
        assert [ln["step"] for ln in lines] == list(range(1, meta["steps"] + 1))
        assert all(np.isfinite(ln["loss"]) for ln in lines)
        assert ("l_tri" in lines[0]) == strategy.startswith("tri"), strategy
    assert seen == set(weights)


def test_rerun_skips_finished_rows_and_reuses_trainings(run_copy, monkeypatch):
    out = run_copy.out
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json")}

    def no_training(*a, **k):
        raise AssertionError("a finished training was rerun")

    monkeypatch.setattr(refiner_training, "train_refiner", no_training)
    monkeypatch.setattr(run, "run_row", lambda *a, **k: pytest.fail("a finished row was rerun"))
    assert run_copy.main() == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json")} == stamps
    monkeypatch.undo()
    # N25 evaluates R6's refiner on fewer tracks: it must reuse R6's training, not train again.
    monkeypatch.setattr(refiner_training, "train_refiner", no_training)
    assert run_copy.main("--only", "N25,KLT-FB,DIS") == 0
    n25 = json.loads((out / "rows" / "N25.json").read_text())
    r6 = json.loads((out / "rows" / "R6.json").read_text())
    assert n25["tracking"] == r6["tracking"]
    assert n25["pnp"]["n"] <= r6["pnp"]["n"]
    assert (out / "figures" / "proxy_tracks.png").exists()
    assert "| DIS |" in (out / "tables.md").read_text()


def test_a_failing_row_is_recorded_and_the_others_still_run(run_copy, monkeypatch):
    out = run_copy.out

    def diverged(*a, **k):
        raise FloatingPointError("loss became NaN")

    monkeypatch.setattr(refiner_training, "train_refiner", diverged)
    assert run_copy.main("--only", "S-gn5,N50") == 1
    assert "FloatingPointError" in (out / "rows" / "S-gn5.error.txt").read_text()
    assert not (out / "rows" / "S-gn5.json").exists()
    assert (out / "rows" / "N50.json").exists()  # shares R6's finished training


def test_rerun_with_another_config_is_refused(run_copy):
    # A copy: the refusal comes before anything is written, but --only rewrites config.json.
    with pytest.raises(run.ConfigMismatchError, match="records a different eval;"):
        run_copy.main("--eval-sequences", "3")
    with pytest.raises(ValueError, match="unknown rows"):
        run_copy.main("--only", "R7")


def test_cached_flow_tracking_matches_tracker(smoke_run):
    from experiments.evaluate import kltnet_track, load_eval_sequences
    from kltnet_jax.pretrained import FlowPredictor
    from kltnet_jax.tracker import Tracker, TrackerConfig

    out = smoke_run
    cfg = configs.make_experiment("smoke", out)
    flow, flow_sha = run.load_flow(cfg, out)
    rows = configs.make_rows(cfg.base)
    model, params, med, meta = run.train_row(rows["R6"], cfg, out, flow, flow_sha)
    assert meta["flow_weights_sha256"] == flow_sha and len(flow_sha) == 64  # the refiner names its coarse flow
    seq = load_eval_sequences(cfg.eval_data, cfg.eval)[0]
    flows = np.load(next((out / "cache" / "eval_flow" / flow_sha[:16]).glob(f"{seq.name}_*.npy")))
    ours = kltnet_track(model, params, med, seq.frames, flows, seq.gt[0])
    # The runner scores the paper's recurrence: the tracker without its half-resolution LK level.
    ref = Tracker(FlowPredictor(flow.model, flow.params), model, params, med, TrackerConfig(coarse_lk=False)).track(
        seq.frames, seq.gt[0]
    )
    np.testing.assert_array_equal(ours.valid, ref.valid)
    np.testing.assert_allclose(ours.tracks, ref.tracks, atol=1e-3)
    np.testing.assert_allclose(ours.weights, ref.weights, rtol=1e-3, atol=1e-6)


def test_rows_are_variants_of_the_base():
    base = configs.make_experiment("smoke", "/tmp/unused").base
    rows = configs.make_rows(base)
    assert tuple(rows) == configs.ROW_NAMES
    assert all(n in rows for names in configs.TABLES.values() for n in names)
    expect = {
        "R2": {"strategy"},
        "R3": {"strategy"},
        "R4": {"strategy"},
        "R3-nll0.005": {"strategy", "lambda_nll"},
        "R4-nll0.005": {"strategy", "lambda_nll"},
        "R5": {"strategy"},
        "R6": set(),
        "P-two": {"refiner"},
        "S-implicit": {"adjoint"},
        "S-gn1": {"tri_iterations"},
        "S-gn5": {"tri_iterations"},
        "S-damp0.01": {"damping"},
        "S-damp1": {"damping"},
    }
    for name, fields in expect.items():
        t = rows[name].train
        changed = {f.name for f in dataclasses.fields(t) if getattr(t, f.name) != getattr(base, f.name)}
        assert changed == fields, name
    # The N rows train exactly R6's refiner, so they share its training run.
    for n in ("N150", "N100", "N50", "N25"):
        assert configs.config_hash(rows[n].train) == configs.config_hash(rows["R6"].train)
    # The readout rows train nothing of their own: R6's / R2's training, a different readout.
    for n, trained in (
        ("R6-lk", "R6"),
        ("R6-lk-prev", "R6"),
        ("R6-lk-ref", "R6"),
        ("R6-lk-seq", "R6"),
        ("R2-lk", "R2"),
    ):
        assert configs.config_hash(rows[n].train) == configs.config_hash(rows[trained].train)
        assert dict(rows[n].readout)["lk_iterations"] > 0 and not rows[trained].readout
        assert configs.config_hash(rows[n]) != configs.config_hash(rows[trained])
    with pytest.raises(ValueError, match="--train-data"):
        configs.make_experiment("cpu", "/tmp/unused")


def test_readout_row_reuses_the_training_and_changes_the_tracks(run_copy, monkeypatch):
    """R6-lk on a copy of the smoke run: no training (R6's refiner is reused), a row of its own,
    tracks that differ from R6's (the LK readout moved them)."""
    out = run_copy.out

    def no_training(*a, **k):
        raise AssertionError("a readout row trained a refiner")

    monkeypatch.setattr(refiner_training, "train_refiner", no_training)
    res = run.run_experiment(run_copy.cfg, out, only=("R6-lk",))  # the original's config (see run_copy)
    assert "R6-lk" in res and res["R6-lk"]["row_config"]["readout"]
    e6 = np.load(out / "rows" / "R6_errors.npy")
    elk = np.load(out / "rows" / "R6-lk_errors.npy")
    assert e6.shape == elk.shape and not np.array_equal(e6, elk)
    assert "| R6-lk |" in (out / "tables.md").read_text()
