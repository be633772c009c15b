"""Path phase: where along one shared reference path each sample of several flights is (0 at the start,
1 at the end), the abscissa of the multimodality study (:mod:`ddbench.analysis.multimodality`) and of its
figures (:mod:`ddbench.analysis.figures`)."""

from __future__ import annotations

import numpy as np

from ddbench.data.flightlog import FlightLog
from ddbench.errors import UserError


def path_phase(logs: list[FlightLog], tol_m: float | None = None) -> list[np.ndarray]:
    """Path phase in [0, 1] for every sample of every flight; checks the flights share one path.

    Phase = cumulative arc length of ``ref_p`` / path length L (L from the longest flight). For a
    stationary reference (path length < 1 mm) phase = (t - t0) / longest duration. Raises UserError
    when references disagree by more than ``tol_m`` (default max(0.05 m, 2 % of the path extent)).
    """
    arcs = []
    for log in logs:
        ref = log.vec("ref_p")
        step = np.linalg.norm(np.diff(ref, axis=0), axis=1)
        arcs.append(np.concatenate([[0.0], np.cumsum(step)]))
    lengths = np.array([a[-1] for a in arcs])
    k = int(np.argmax(lengths))
    L = float(lengths[k])
    if L < 1e-3:  # stationary reference: phase by time
        durations = [log.t[-1] - log.t[0] for log in logs]
        T = max(max(durations), 1e-9)
        refs = np.array([log.vec("ref_p")[0] for log in logs])
        spread = float(np.max(np.linalg.norm(refs - refs[k], axis=1)))
        if spread > (tol_m if tol_m is not None else 0.05):
            i = int(np.argmax(np.linalg.norm(refs - refs[k], axis=1)))
            raise UserError(f"flight {i} holds ref_p {np.round(refs[i], 3).tolist()} but flight {k} holds "
                            f"{np.round(refs[k], 3).tolist()}: analyse repeated flights of one path only")
        return [(log.t - log.t[0]) / T for log in logs]
    tmpl_ref = logs[k].vec("ref_p")
    s_t, idx = np.unique(arcs[k], return_index=True)
    extent = float(np.max(np.ptp(tmpl_ref, axis=0)))
    tol = tol_m if tol_m is not None else max(0.05, 0.02 * extent)
    for i, (log, arc) in enumerate(zip(logs, arcs)):
        if i == k:
            continue
        ref = log.vec("ref_p")
        s_i = np.clip(arc, 0.0, L)
        tmpl_at = np.stack([np.interp(s_i, s_t, tmpl_ref[idx, j]) for j in range(3)], axis=1)
        err = float(np.max(np.linalg.norm(ref - tmpl_at, axis=1)))
        if err > tol:
            raise UserError(f"flight {i}'s reference path differs from flight {k}'s by {err:.3f} m "
                            f"(tolerance {tol:.3f} m): analyse repeated flights of one path only")
    return [a / L for a in arcs]
