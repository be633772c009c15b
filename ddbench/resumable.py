"""Resumable pipeline stages: a stage is skipped when its outputs still match its config.

After a stage runs, ``OUT/.stages/<name>.json`` records the hash of its configuration
(:func:`ddbench.provenance.config_hash` of any JSON-serialisable description of what the stage
computes), the SHA-256 of every output file it wrote and its wall time. A later run skips the stage iff the config hash is the same and every recorded
output file still exists with the recorded content; otherwise the stage runs again (its own caches —
trained models, flown cells — make a rerun of an interrupted stage continue where it stopped). The
recorded wall time is carried into the run's summary, so a pipeline run in pieces still reports the
wall time of every stage.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from ddbench.io import write_json
from ddbench.provenance import config_hash

STAMP_DIR = ".stages"


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Stages:
    """The stamps of one output folder. ``run(name, config, fn, outputs)`` runs ``fn()`` unless the
    stamp of ``name`` matches; ``outputs()`` lists the files the stage wrote (called after it ran)."""

    def __init__(self, out: str | Path, log: Callable[[str], None] = print, resume: bool = True):
        self.out, self.log, self.resume = Path(out), log, resume
        self.dir = self.out / STAMP_DIR
        self.wall_s: dict[str, float] = {}
        self.skipped: list[str] = []

    def _stamp(self, name: str) -> Path:
        return self.dir / f"{name}.json"

    def matches(self, name: str, config: Any) -> dict | None:
        """The stamp of ``name`` if its config and every output are unchanged, else None."""
        p = self._stamp(name)
        if not p.is_file():
            return None
        try:
            st = json.loads(p.read_text())
        except ValueError:
            return None
        if st.get("config_hash") != config_hash(config):
            return None
        for rel, digest in st.get("outputs", {}).items():
            f = self.out / rel
            if not f.is_file() or _file_hash(f) != digest:
                return None
        return st

    def run(self, name: str, config: Any, fn: Callable[[], Any], outputs: Callable[[], Iterable[Path]]) -> bool:
        """Run the stage unless it matches; returns True if it ran."""
        st = self.matches(name, config) if self.resume else None
        if st is not None:
            self.wall_s[name] = float(st["wall_s"])
            self.skipped.append(name)
            self.log(f"== {name}: skipped, its outputs match its config (it took {st['wall_s']:.0f} s)")
            return False
        t0 = time.perf_counter()
        fn()
        wall = round(time.perf_counter() - t0, 1)
        files = sorted({Path(f).resolve() for f in outputs() if Path(f).is_file()})
        root = self.out.resolve()
        write_json(self._stamp(name), {
            "stage": name, "config_hash": config_hash(config), "wall_s": wall,
            "outputs": {str(f.relative_to(root)): _file_hash(f) for f in files if f.is_relative_to(root)}})
        self.wall_s[name] = wall
        return True
