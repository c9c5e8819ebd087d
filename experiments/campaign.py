"""A training run that outlives its machine: snapshot and restore of a run directory's resume state.

A long stage-2 campaign spans sessions, and its run directory (``runs/...``, not tracked) goes
with the machine it ran on. ``snapshot`` copies what exact resumption needs -- ``config.json``,
``metrics.jsonl`` and the latest checkpoint (parameters, optimiser state, PRNG key, cumulative
wall time) -- into a folder the repository can track (about 1.2 MB for the refiner), with a
manifest of SHA-256 sums. ``restore`` checks the sums and puts the state back into a run
directory; the unchanged training command then resumes from it bit for bit
(``kltnet_jax.train.fit``'s exact resume). The caches (``flow_cache/``, ``gray_cache/``) are not
copied: the training command rebuilds them from the data, which ``data_gen`` regenerates from
its seed.

    python -m experiments.campaign snapshot runs/campaign_r6 experiments/campaigns/r6_mix/state
    python -m experiments.campaign restore experiments/campaigns/r6_mix/state runs/campaign_r6
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from datetime import UTC, datetime
from pathlib import Path

MANIFEST = "MANIFEST.json"
_RUN_FILES = ("config.json", "metrics.jsonl")
_CHECKPOINTS = "checkpoints"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files_under(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _latest_step(workdir: Path) -> int | None:
    if not (workdir / _CHECKPOINTS).is_dir():
        return None
    from kltnet_jax.train import RunCheckpoints  # orbax knows which step folders are complete

    with RunCheckpoints(workdir, read_only=True) as ckpts:
        return ckpts.latest_step()


def snapshot(workdir: Path, dest: Path, /) -> int:
    """Copy the resume state of run directory ``workdir`` into ``dest`` (replaced as a whole, so
    a crash mid-copy leaves the previous snapshot); returns the checkpoint step copied."""
    workdir, dest = Path(workdir), Path(dest)
    step = _latest_step(workdir)
    if step is None:
        raise FileNotFoundError(f"{workdir}: no checkpoints to snapshot")
    missing = [name for name in _RUN_FILES if not (workdir / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{workdir}: missing {', '.join(missing)}; not a training run directory")
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in _RUN_FILES:
        shutil.copy2(workdir / name, tmp / name)
    shutil.copytree(workdir / _CHECKPOINTS / str(step), tmp / _CHECKPOINTS / str(step))
    manifest = {
        "step": step,
        "source": str(workdir),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "files": {str(rel): _sha256(tmp / rel) for rel in _files_under(tmp)},
    }
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    old = dest.with_name(dest.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if dest.exists():
        os.replace(dest, old)
    os.replace(tmp, dest)
    shutil.rmtree(old, ignore_errors=True)
    return step


def read_manifest(snap: Path) -> dict:
    """The manifest of snapshot ``snap``, after checking every file against its SHA-256 sum."""
    snap = Path(snap)
    path = snap / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest; not a snapshot made by `experiments.campaign snapshot`")
    manifest = json.loads(path.read_text())
    present = {str(rel) for rel in _files_under(snap)} - {MANIFEST}
    if present != set(manifest["files"]):
        raise ValueError(
            f"{snap}: files differ from the manifest (extra {sorted(present - set(manifest['files']))}, "
            f"missing {sorted(set(manifest['files']) - present)})"
        )
    for rel, digest in manifest["files"].items():
        if _sha256(snap / rel) != digest:
            raise ValueError(f"{snap / rel}: SHA-256 differs from {MANIFEST}; the snapshot is damaged")
    return manifest


def restore(snap: Path, workdir: Path, /) -> int:
    """Put snapshot ``snap`` into run directory ``workdir``; returns the step the run resumes from.

    A run directory that already holds this step or a later one is left as it is (its own state
    is newer); one whose ``config.json`` records another experiment is refused.
    """
    snap, workdir = Path(snap), Path(workdir)
    manifest = read_manifest(snap)
    step = int(manifest["step"])
    have = _latest_step(workdir)
    if have is not None and have >= step:
        return have
    if (workdir / "config.json").is_file():
        from kltnet_jax.train import run_identity  # a moved run directory is the same run

        ours = json.loads((workdir / "config.json").read_text())
        theirs = json.loads((snap / "config.json").read_text())
        if run_identity(ours) != run_identity(theirs):
            raise ValueError(
                f"{workdir / 'config.json'} records another experiment than {snap / 'config.json'}; "
                "restore into an empty run directory"
            )
    workdir.mkdir(parents=True, exist_ok=True)
    for name in _RUN_FILES:
        tmp = workdir / (name + ".tmp")
        shutil.copy2(snap / name, tmp)
        os.replace(tmp, workdir / name)
    target = workdir / _CHECKPOINTS / str(step)
    tmp = target.with_name(target.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(snap / _CHECKPOINTS / str(step), tmp)
    os.replace(tmp, target)
    return step


def main(argv: list[str] | None = None) -> None:
    import tyro

    def _snapshot(workdir: Path, dest: Path, /) -> None:
        """Copy a run directory's resume state (config, metrics, latest checkpoint) into DEST."""
        print(f"snapshot of step {snapshot(workdir, dest)} written to {dest}")

    def _restore(snap: Path, workdir: Path, /) -> None:
        """Put a snapshot back into a run directory; the training command then resumes from it."""
        print(f"{workdir} resumes from step {restore(snap, workdir)}")

    tyro.extras.subcommand_cli_from_dict({"snapshot": _snapshot, "restore": _restore}, args=argv)


if __name__ == "__main__":
    main()
