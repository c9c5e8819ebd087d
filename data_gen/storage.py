"""On-disk dataset format: atomic writes, resumable generation, checksums and verification.

Layout (one directory per sequence; every array is a plain ``.npy`` readable with ``np.load``)::

    DIR/manifest.json               format, generator version, preset, full config, base seed and,
                                    per finished sequence, its seed and the sha256 of every file
    DIR/seq_00000/frames/000000.png colour frame j (8-bit RGB PNG)
    DIR/seq_00000/depth.npy         (T, H, W) float32 z-depth, metres (0 = no surface)
    DIR/seq_00000/K.npy             (3, 3) float64 intrinsics
    DIR/seq_00000/T_world_cam.npy   (T, 4, 4) float64 camera-to-world poses
    DIR/seq_00000/tracks.npy        (T, P, 2) float32 GT track positions (pixels; NaN = behind camera)
    DIR/seq_00000/visible.npy       (T, P) bool visibility
    DIR/seq_00000/parallax.npy      (T, P) float32 parallax to frame 0 (radians)
    DIR/seq_00000/points_world.npy  (P, 3) float64 tracked 3-D points
    DIR/seq_00000/sequence.json     the sequence's seed and file checksums; written last, so its
                                    presence marks a complete sequence

The EuRoC ASL layout (``python -m data_gen --format euroc``, :mod:`data_gen.euroc_write`) goes
through the same resumable loop (:func:`generate_dataset`): each ``seq_XXXXX/`` then holds ``mav0/``
and ``kltnet_extra/`` (the arrays above) beside its ``sequence.json``, and the manifest says
``"layout": "euroc"`` (native manifests have no ``layout`` key).

Pixel centres are at integer (x, y) = (column, row).  Dense GT flow is not stored: it is exact and
cheap to recompute from depth + poses (:meth:`Dataset.flow_pair`).  Every file is written to a
temporary name and renamed into place, so a crash never leaves a half-written file under a real
name; a rerun removes unfinished sequence directories and regenerates them, skipping finished
ones, and yields the same bytes as an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io as _io
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .config import DatasetConfig, TrackConfig
from .gt import Tracks, compute_tracks, gt_flow
from .sequence import Sequence, generate_sequence

FORMAT = "kltnet-data_gen"
FORMAT_VERSION = 1
GENERATOR_VERSION = "1.0.0"
ARRAYS = ("depth", "K", "T_world_cam", "tracks", "visible", "parallax", "points_world")


class DatasetError(RuntimeError):
    """A dataset file is missing, truncated or does not match its checksum; the message names it."""


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def atomic_write(path: Path, data: bytes) -> str:
    """Write ``data`` to a temporary sibling, fsync, rename over ``path``; returns the sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return sha256(data)


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = _io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _png_bytes(rgb: np.ndarray) -> bytes:
    ok, enc = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return enc.tobytes()


def sequence_seed(cfg: DatasetConfig, index: int) -> np.random.SeedSequence:
    """Seed of sequence ``index``: independent of how many sequences are generated or resumed."""
    return np.random.SeedSequence([cfg.seed, cfg.seed_salt, index])


# Config fields added after format version 1, left out of the manifest while unset (None), so
# datasets made before they existed keep byte-identical manifests and still resume.
_LATER_FIELDS = (
    ("sequence", "imu"),
    ("sequence", "camera", "max_accel"),
    ("sequence", "camera", "max_view_turn_deg"),
    ("sequence", "photometric", "sensor"),
)


def config_dict(cfg: DatasetConfig) -> dict:
    """JSON-normalised config (tuples become lists), as stored in the manifest."""
    d = json.loads(json.dumps(dataclasses.asdict(cfg)))
    for *parents, name in _LATER_FIELDS:
        node = d
        for key in parents:
            node = node[key]
        if name in node and node[name] is None:
            del node[name]
    return d


def write_arrays(out: Path, seq: Sequence, tracks: Tracks, prefix: str = "") -> dict[str, str]:
    """Write the :data:`ARRAYS` (depth, K, poses, GT tracks) as ``out/prefix<name>.npy``.

    Returns ``{relative path: sha256}`` with paths relative to ``out`` (``prefix`` included).
    """
    arrays = dict(
        depth=seq.depth.astype(np.float32),
        K=seq.K.astype(np.float64),
        T_world_cam=seq.T_world_cam.astype(np.float64),
        tracks=tracks.tracks,
        visible=tracks.visible,
        parallax=tracks.parallax,
        points_world=tracks.points_world,
    )
    files: dict[str, str] = {}
    for name in ARRAYS:
        rel = f"{prefix}{name}.npy"
        files[rel] = atomic_write(out / rel, _npy_bytes(arrays[name]))
    return files


def write_record(out: Path, meta: dict, files: dict[str, str]) -> None:
    """Write ``sequence.json`` (``meta`` plus the checksums): the marker of a finished sequence."""
    record = dict(meta, files=files)
    atomic_write(out / "sequence.json", (json.dumps(record, indent=1, sort_keys=True) + "\n").encode())


def write_sequence(out: Path, seq: Sequence, tracks: Tracks, meta: dict) -> dict[str, str]:
    """Write one sequence directory; ``sequence.json`` (with the checksums) goes last."""
    files: dict[str, str] = {}
    for j, frame in enumerate(seq.frames):
        rel = f"frames/{j:06d}.png"
        files[rel] = atomic_write(out / rel, _png_bytes(frame))
    files.update(write_arrays(out, seq, tracks))
    write_record(out, meta, files)
    return files


def _check_files(seq_dir: Path, files: dict[str, str]) -> list[str]:
    problems = []
    for rel, digest in files.items():
        p = seq_dir / rel
        if not p.is_file():
            problems.append(f"{p}: missing")
        elif sha256(p.read_bytes()) != digest:
            problems.append(f"{p}: checksum mismatch (truncated or corrupted)")
    return problems


def _read_manifest(root: Path) -> dict:
    path = root / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing (not a data_gen dataset, or generation never finished a sequence)")
    try:
        man = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: corrupt ({e})") from e
    if man.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a {FORMAT} manifest")
    return man


NATIVE = "native"
"""The layout described in this module's docstring (``manifest.json`` without a ``layout`` key)."""


def _write_manifest(root: Path, cfg: DatasetConfig, preset: str, records: list[dict], layout: str) -> None:
    man = dict(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        generator_version=GENERATOR_VERSION,
        preset=preset,
        seed=cfg.seed,
        config=config_dict(cfg),
        complete=len(records) == cfg.sequences,
        sequences=records,
    )
    if layout != NATIVE:
        man["layout"] = layout  # absent = native, so native manifests keep their original bytes
    atomic_write(root / "manifest.json", (json.dumps(man, indent=1, sort_keys=True) + "\n").encode())


SequenceWriter = Callable[[Path, DatasetConfig, np.random.SeedSequence, dict], dict[str, str]]
"""``write(seq_dir, cfg, seed, meta) -> {relative path: sha256}``: generate one sequence and write
it, ``sequence.json`` (via :func:`write_record`) last; may add entries to ``meta``."""


def _write_native(seq_dir: Path, cfg: DatasetConfig, seed: np.random.SeedSequence, meta: dict) -> dict[str, str]:
    seq = generate_sequence(cfg.sequence, seed)
    tracks = compute_tracks(seq, cfg.tracks)
    meta["tracks"] = int(tracks.points_world.shape[0])
    return write_sequence(seq_dir, seq, tracks, meta)


def write_dataset(
    root: str | Path,
    cfg: DatasetConfig,
    preset: str = "custom",
    progress: Callable[[int, int], None] | None = None,
) -> list[str]:
    """Generate (or resume) ``cfg.sequences`` sequences under ``root``; returns the sequence names.

    Finished sequences (``sequence.json`` present and every checksum matching) are skipped; any
    other sequence directory is removed and regenerated.  A rerun with a different config fails.
    ``progress(done, total)`` is called after every sequence.
    """
    return generate_dataset(root, cfg, _write_native, NATIVE, preset, progress)


def generate_dataset(
    root: str | Path,
    cfg: DatasetConfig,
    write: SequenceWriter,
    layout: str,
    preset: str = "custom",
    progress: Callable[[int, int], None] | None = None,
) -> list[str]:
    """:func:`write_dataset` with any per-sequence layout (``write``), recorded in the manifest."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if (root / "manifest.json").exists():
        man = _read_manifest(root)
        if man["config"] != config_dict(cfg):
            raise DatasetError(f"{root}: existing dataset was made with a different config; use a new --out")
        if man.get("layout", NATIVE) != layout:
            raise DatasetError(
                f"{root}: existing dataset has layout {man.get('layout', NATIVE)!r}, not {layout!r}; use a new --out"
            )
    records, names = [], []
    for i in range(cfg.sequences):
        name = f"seq_{i:05d}"
        seq_dir = root / name
        seed = sequence_seed(cfg, i)
        meta = dict(name=name, seed=[int(x) for x in seed.entropy], frames=cfg.sequence.frames)
        rec = None
        if (seq_dir / "sequence.json").is_file():
            try:
                old = json.loads((seq_dir / "sequence.json").read_text())
                if old.get("seed") == meta["seed"] and not _check_files(seq_dir, old["files"]):
                    rec = old
            except (json.JSONDecodeError, KeyError, UnicodeDecodeError):
                rec = None
        if rec is None:
            if seq_dir.exists():
                shutil.rmtree(seq_dir)  # an interrupted or damaged sequence is regenerated from scratch
            files = write(seq_dir, cfg, seed, meta)
            rec = dict(meta, files=files)
        records.append(rec)
        names.append(name)
        _write_manifest(root, cfg, preset, records, layout)
        if progress is not None:
            progress(i + 1, cfg.sequences)
    return names


def verify_dataset(root: str | Path) -> list[str]:
    """Every problem found (missing/corrupt files, unfinished sequences), each naming its file; [] if sound."""
    root = Path(root)
    try:
        man = _read_manifest(root)
    except DatasetError as e:
        return [str(e)]
    problems = []
    for rec in man["sequences"]:
        seq_dir = root / rec["name"]
        problems += _check_files(seq_dir, rec["files"])
        sj = seq_dir / "sequence.json"
        try:
            if json.loads(sj.read_text())["files"] != rec["files"]:
                problems.append(f"{sj}: disagrees with manifest.json")
        except (OSError, json.JSONDecodeError, KeyError, UnicodeDecodeError):
            problems.append(f"{sj}: missing or corrupt")
    expected = man["config"]["sequences"]
    if len(man["sequences"]) != expected:
        problems.append(f"{root / 'manifest.json'}: {len(man['sequences'])} of {expected} sequences finished")
    return problems


def _load_npy(path: Path, mmap: bool = False) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"{path}: unreadable, truncated or corrupt ({e})") from e


def _load_png(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: unreadable, truncated or corrupt PNG")
    return img[..., ::-1]


def _sequence_record(seq_dir: Path) -> dict:
    sj = seq_dir / "sequence.json"
    if not sj.is_file():
        raise DatasetError(f"{sj}: missing (sequence unfinished; rerun the generator to complete it)")
    try:
        return json.loads(sj.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{sj}: corrupt ({e})") from e


def load_sequence(seq_dir: str | Path, verify: bool = False) -> Sequence:
    """Read a sequence directory back (``verify`` also checks every checksum first)."""
    seq_dir = Path(seq_dir)
    rec = _sequence_record(seq_dir)
    if verify and (problems := _check_files(seq_dir, rec["files"])):
        raise DatasetError("; ".join(problems))
    n = rec["frames"]
    frames = np.stack([_load_png(seq_dir / f"frames/{j:06d}.png") for j in range(n)])
    return Sequence(
        frames, _load_npy(seq_dir / "depth.npy"), _load_npy(seq_dir / "K.npy"), _load_npy(seq_dir / "T_world_cam.npy")
    )


def load_frames(seq_dir: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(frames (T, H, W, 3) uint8, K, T_world_cam)`` of a sequence directory, without its depth
    (what stage-2 training reads: the depth maps are 4x the size of the frames)."""
    seq_dir = Path(seq_dir)
    rec = _sequence_record(seq_dir)
    frames = np.stack([_load_png(seq_dir / f"frames/{j:06d}.png") for j in range(rec["frames"])])
    return frames, _load_npy(seq_dir / "K.npy"), _load_npy(seq_dir / "T_world_cam.npy")


def load_tracks(seq_dir: str | Path) -> Tracks:
    """The GT tracks of a sequence directory."""
    seq_dir = Path(seq_dir)
    _sequence_record(seq_dir)
    return load_track_arrays(seq_dir)


def load_track_arrays(array_dir: Path) -> Tracks:
    """The GT tracks stored by :func:`write_arrays` in ``array_dir`` (no completeness check)."""
    a = {k: _load_npy(array_dir / f"{k}.npy") for k in ("tracks", "visible", "parallax", "points_world")}
    return Tracks(a["tracks"], a["visible"], a["parallax"], a["points_world"])


@dataclasses.dataclass(frozen=True)
class FlowPair:
    """Two consecutive frames and the GT flow between them (full-resolution pixels)."""

    frame0: np.ndarray
    """``(H, W, 3)`` uint8 frame i."""
    frame1: np.ndarray
    """``(H, W, 3)`` uint8 frame i + 1."""
    flow: np.ndarray
    """``(H, W, 2)`` float32 flow from frame i to i + 1 in full-resolution pixels (0 where invalid)."""
    valid: np.ndarray
    """``(H, W)`` bool validity (see :func:`data_gen.gt.gt_flow`)."""


class Dataset:
    """A generated dataset opened for training: sequences with tracks, and consecutive flow pairs."""

    def __init__(self, root: str | Path, verify: bool = False):
        self.root = Path(root)
        man = _read_manifest(self.root)
        if man.get("layout", NATIVE) != NATIVE:
            raise DatasetError(
                f"{self.root / 'manifest.json'}: layout {man['layout']!r} is not the native "
                "training layout (read EuRoC sequences with data_gen.read_euroc)"
            )
        if verify and (problems := verify_dataset(self.root)):
            raise DatasetError("; ".join(problems))
        self.manifest = man
        self.names: list[str] = [r["name"] for r in man["sequences"]]
        self._frames = [int(r["frames"]) for r in man["sequences"]]
        self._pairs = [(s, i) for s, n in enumerate(self._frames) for i in range(n - 1)]
        self._track_cfg = TrackConfig(**man["config"]["tracks"])

    def __len__(self) -> int:
        return len(self.names)

    def sequence(self, i: int) -> Sequence:
        return load_sequence(self.root / self.names[i])

    def tracks(self, i: int) -> Tracks:
        return load_tracks(self.root / self.names[i])

    def frames(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(frames uint8 (T, H, W, 3), K, T_world_cam)`` of sequence ``i`` (no depth)."""
        return load_frames(self.root / self.names[i])

    def calibration(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(K, T_world_cam)`` of sequence ``i``, without decoding a frame."""
        d = self.root / self.names[i]
        _sequence_record(d)
        return _load_npy(d / "K.npy"), _load_npy(d / "T_world_cam.npy")

    @property
    def num_flow_pairs(self) -> int:
        return len(self._pairs)

    def flow_pair(self, k: int) -> FlowPair:
        """Pair ``k`` over all sequences (frames i, i + 1); flow recomputed exactly from depth + pose."""
        s, i = self._pairs[k]
        d = self.root / self.names[s]
        depth = _load_npy(d / "depth.npy", mmap=True)
        T = _load_npy(d / "T_world_cam.npy")
        flow, valid = gt_flow(
            np.asarray(depth[i]), np.asarray(depth[i + 1]), _load_npy(d / "K.npy"), T[i], T[i + 1], self._track_cfg
        )
        return FlowPair(_load_png(d / f"frames/{i:06d}.png"), _load_png(d / f"frames/{i + 1:06d}.png"), flow, valid)
