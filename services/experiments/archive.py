"""The run archive: what a finished training run leaves in the repository, so that a fresh checkout
can rebuild a report without training again.

The run store (``runs/experiments/KEY/``) holds everything a run made, its replay included (hundreds
of MB a run), and does not survive a new checkout: a report that took hours of training had to be
trained again from nothing. The archive (``docs/results/runs/KEY/``, committed) keeps of each run
what the reports read, in about 0.2 MB: ``config.json``, the episode rows (``metrics.jsonl.gz``),
the traced episodes where there are any (``traces.jsonl.gz``) and the global model (``model.pt``).

Trade-off: it does not keep ``resume.pt`` (the swarm's own networks, one per UAV, and the replay;
5-15 MB a run without the replay). A run restored from the archive is finished for every report
that reads its rows and its global model; a report row that flies the swarm's own networks needs
the run in the store (``has_swarm``), and says so where it is left out.
"""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

ARCHIVE = Path(__file__).resolve().parents[2] / "docs" / "results" / "runs"
PLAIN = ("config.json", "model.pt")
ZIPPED = ("metrics.jsonl", "traces.jsonl")


def save(folder: Path, archive: Path = ARCHIVE) -> Path:
    """Copy a finished run's archived files from the store folder into ``archive/KEY/``."""
    dest = Path(archive) / Path(folder).name
    dest.mkdir(parents=True, exist_ok=True)
    for name in PLAIN:
        shutil.copyfile(Path(folder) / name, dest / name)
    for name in ZIPPED:
        src = Path(folder) / name
        if src.exists():
            # mtime 0: the same rows give the same bytes, so re-archiving a run changes nothing in git
            with open(src, "rb") as f, gzip.GzipFile(dest / f"{name}.gz", "wb", mtime=0) as out:
                shutil.copyfileobj(f, out)
    return dest


def restore(key: str, store: Path, archive: Path = ARCHIVE) -> bool:
    """Put an archived run into the store (``store/KEY/``) unless the store has its model already;
    True if the store now holds the archived run."""
    src, dest = Path(archive) / key, Path(store) / key
    if not (src / "model.pt").exists() or (dest / "model.pt").exists():
        return False
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "resume.pt").unlink(missing_ok=True)  # an interrupted run's: not the archived run's swarm
    for name in PLAIN:
        shutil.copyfile(src / name, dest / name)
    for name in ZIPPED:
        (dest / name).unlink(missing_ok=True)
        if (src / f"{name}.gz").exists():
            with gzip.open(src / f"{name}.gz", "rb") as f, open(dest / name, "wb") as out:
                shutil.copyfileobj(f, out)
    return True


def has_swarm(folder: Path) -> bool:
    """Whether a run folder holds the swarm's own networks (``resume.pt``): not after a restore."""
    return (Path(folder) / "resume.pt").exists()
