"""Determinism, resume after interruption, verification and clear load errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from dg_helpers import H, W

from data_gen import storage
from data_gen.__main__ import main as cli_main
from data_gen.presets import preset
from data_gen.sequence import generate_sequence


def _cfg(seed=0, sequences=3):
    return preset("debug", sequences=sequences, frames=4, seed=seed, width=W, height=H)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ref")
    storage.write_dataset(root, _cfg(), preset="debug")
    return root


def test_same_seed_identical_files(reference, tmp_path):
    storage.write_dataset(tmp_path, _cfg(), preset="debug")
    a, b = _tree(reference), _tree(tmp_path)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert storage.verify_dataset(tmp_path) == []


def test_different_seeds_different_scenes():
    cfg = _cfg().sequence
    s0, s1 = generate_sequence(cfg, 0), generate_sequence(cfg, 1)
    assert not np.array_equal(s0.frames, s1.frames)
    assert not np.allclose(s0.T_world_cam, s1.T_world_cam)
    assert not np.allclose(s0.depth, s1.depth)
    # ... and sequence seeds differ between presets with the same --seed (held-out evaluation).
    assert storage.sequence_seed(preset("train"), 0).entropy != storage.sequence_seed(preset("eval"), 0).entropy


def test_interrupted_then_resumed_equals_uninterrupted(reference, tmp_path, monkeypatch):
    real = storage.atomic_write
    calls = {"n": 0}

    def flaky(path, data):
        calls["n"] += 1
        if calls["n"] == 20:  # part-way through the second sequence (12 files per sequence + manifest)
            Path(path).with_name(f".{Path(path).name}.tmp").write_bytes(data[: len(data) // 2])
            raise KeyboardInterrupt
        return real(path, data)

    monkeypatch.setattr(storage, "atomic_write", flaky)
    with pytest.raises(KeyboardInterrupt):
        storage.write_dataset(tmp_path, _cfg(), preset="debug")
    monkeypatch.setattr(storage, "atomic_write", real)
    assert (tmp_path / "seq_00000" / "sequence.json").exists()
    assert not (tmp_path / "seq_00001" / "sequence.json").exists()
    assert storage.verify_dataset(tmp_path)  # unfinished: reported, not silently accepted
    with pytest.raises(storage.DatasetError, match="sequence.json"):
        storage.load_sequence(tmp_path / "seq_00001")

    # The finished sequence is skipped on resume, not regenerated.
    mtime = (tmp_path / "seq_00000" / "depth.npy").stat().st_mtime_ns
    assert (
        cli_main(
            [
                "--out",
                str(tmp_path),
                "--preset",
                "debug",
                "--sequences",
                "3",
                "--frames",
                "4",
                "--width",
                str(W),
                "--height",
                str(H),
            ]
        )
        == 0
    )
    assert (tmp_path / "seq_00000" / "depth.npy").stat().st_mtime_ns == mtime
    a, b = _tree(reference), _tree(tmp_path)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


def _copy(src: Path, dst: Path) -> Path:
    for rel, data in _tree(src).items():
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        (dst / rel).write_bytes(data)
    return dst


@pytest.mark.parametrize("victim", ["seq_00001/depth.npy", "seq_00002/frames/000003.png", "seq_00000/tracks.npy"])
def test_verify_names_corrupted_file(reference, tmp_path, capsys, victim):
    root = _copy(reference, tmp_path)
    assert cli_main(["--out", str(root), "--verify"]) == 0
    p = root / victim
    data = p.read_bytes()
    if victim.endswith("depth.npy"):
        p.write_bytes(data[: len(data) - 100])  # truncated
    else:
        p.write_bytes(data[:-20] + bytes(b ^ 0xFF for b in data[-20:]))  # bit rot, same size
    assert cli_main(["--out", str(root), "--verify"]) == 1
    err = capsys.readouterr().err
    assert str(p) in err and err.count("error:") == 1
    if victim.endswith("depth.npy"):
        with pytest.raises(storage.DatasetError, match="depth.npy"):
            storage.load_sequence(root / "seq_00001")
    # A rerun of the generator repairs the damaged sequence.
    storage.write_dataset(root, _cfg(), preset="debug")
    assert storage.verify_dataset(root) == []


def test_missing_file_and_mismatched_config_are_clear_errors(reference, tmp_path):
    root = _copy(reference, tmp_path)
    (root / "seq_00000" / "K.npy").unlink()
    assert any("K.npy: missing" in p for p in storage.verify_dataset(root))
    with pytest.raises(storage.DatasetError, match="K.npy"):
        storage.load_sequence(root / "seq_00000")
    with pytest.raises(storage.DatasetError, match="different config"):
        storage.write_dataset(root, _cfg(seed=7), preset="debug")
    assert storage.verify_dataset(tmp_path / "nowhere")[0].endswith(
        "missing (not a data_gen dataset, or generation never finished a sequence)"
    )


def test_dataset_api_round_trip(reference):
    ds = storage.Dataset(reference, verify=True)
    assert len(ds) == 3 and ds.num_flow_pairs == 3 * 3
    seq, tr = ds.sequence(1), ds.tracks(1)
    assert seq.frames.shape == (4, H, W, 3) and seq.depth.dtype == np.float32
    assert tr.tracks.shape[0] == 4 and tr.visible[0].all()
    pair = ds.flow_pair(4)  # sequence 1, frames 1 -> 2
    assert pair.flow.shape == (H, W, 2) and pair.valid.mean() > 0.5
    np.testing.assert_array_equal(pair.frame0, seq.frames[1])
    man = json.loads((reference / "manifest.json").read_text())
    assert man["complete"] and man["generator_version"] == storage.GENERATOR_VERSION
    assert set(man["sequences"][0]["files"]) >= {"depth.npy", "frames/000000.png", "tracks.npy"}
