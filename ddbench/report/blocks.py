"""Report blocks by training set: the distribution-shift split of a run's records.

A task may train its models on several training sets (``[training]`` plus ``[training_sets.NAME]``,
see :mod:`ddbench.eval.task`); each record carries its method's set label as ``training_set`` — ""
for a method that learns nothing from data (PID, L1, the nominal / indi / oracle references).
Block *L* holds the records labelled *L* and the unlabelled ones: every block is a complete
comparison (its learned rows beside the same reference rows, which were flown once), with its own
reference method, tests, Holm family, verdict and aggregates.

The first block is the ``[training]`` set and keeps the table's usual name (``table-II``); the
others are named ``<name>-<label slug>`` (``table-II-in-dist``). Records with one label, or none
(runs from before ``training_set`` existed), are one block with no label: reports are unchanged.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import pandas as pd


@dataclass(frozen=True)
class Block:
    label: str                  # "" when the run has a single training set
    reference: str              # the block's reference method
    records: pd.DataFrame
    collect: str = ""           # the set's collect preset / spec / dataset, for the footnote


def slug(label: str) -> str:
    """A file-name-safe form of a label: ``in-dist`` -> ``in-dist``, ``my set`` -> ``my-set``."""
    return re.sub(r"[^A-Za-z0-9]+", "-", str(label)).strip("-").lower() or "set"


def _task_sets(task: dict) -> list[tuple[str, str, str]]:
    """(label, reference method, data source) of the task's training sets in task order, [training] first."""
    out = []
    tr = task.get("training") or {}
    if tr.get("label"):
        out.append((tr["label"], task.get("reference_method", "DM-AC"), tr.get("collect") or tr.get("dataset") or ""))
    for ts in (task.get("training_sets") or {}).values():
        out.append((ts["label"], ts.get("reference_method") or task.get("reference_method", "DM-AC"),
                    ts.get("collect") or ts.get("dataset") or ""))
    return out


def training_blocks(records: pd.DataFrame, task: dict) -> list[Block]:
    """The blocks of ``records`` (see the module doc), in the task's order of training sets."""
    ref = task.get("reference_method", "DM-AC")
    if "training_set" not in records.columns:
        return [Block("", ref, records)]
    lab = records["training_set"].fillna("").astype(str)
    present = [x for x in dict.fromkeys(lab) if x]
    if len(present) <= 1:
        return [Block("", ref, records)]
    sets = {label: (r, src) for label, r, src in _task_sets(task)}
    order = [x for x in sets if x in present] + sorted(x for x in present if x not in sets)
    return [Block(x, sets.get(x, (ref, ""))[0], records[(lab == x) | (lab == "")], sets.get(x, ("", ""))[1])
            for x in order]


def block_name(base: str, block: Block, first: bool) -> str:
    """``base`` for the first block (or a run without blocks), ``base-<slug>`` for the others."""
    return base if first or not block.label else f"{base}-{slug(block.label)}"


def block_footnote(block: Block) -> str:
    src = f" ({block.collect})" if block.collect else ""
    return (f"Training set '{block.label}'{src}: rows whose model learns from data were trained on it; "
            "PID, L1 and the data-free references (nominal, indi, oracle) are the same flights in every block.")
