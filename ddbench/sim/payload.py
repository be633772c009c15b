"""Payload: extra mass per trial at the CoM, and mid-flight pick-up / drop events.

Mass m_b = m_vehicle + payload_b; a payload of offset r (body) adds inertia kg (|r|^2 1 - r r^T)
(diagonal). Events (t, delta_kg) apply to every trial at the first physics step with t_step >= t.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ddbench.errors import UserError


class PayloadSchedule:
    def __init__(self, vehicle_mass: float, payload_kg: float | np.ndarray, batch: int,
                 events: Sequence[tuple[float, float]] = (), offset=(0.0, 0.0, 0.0)):
        pay = np.broadcast_to(np.asarray(payload_kg, dtype=float), (batch,)).copy()
        if pay.shape != (batch,):
            raise UserError(f"payload_kg: expected a scalar or {batch} values, got shape {np.shape(payload_kg)}")
        self.m0 = float(vehicle_mass)
        self.payload = pay
        self.r = np.asarray(offset, dtype=float)
        self.events = sorted((float(t), float(d)) for t, d in events)
        self._next = 0
        self._check(self.payload)
        tot = self.payload.copy()
        for t, d in self.events:
            tot = tot + d
            self._check(tot, f" after the event at t = {t} s")

    def _check(self, pay, when=""):
        if np.any(self.m0 + pay <= 0) or not np.all(np.isfinite(pay)):
            raise UserError(f"payload: the total mass must stay positive{when} (vehicle {self.m0} kg, payload {pay.min()} kg)")

    @property
    def mass(self) -> np.ndarray:
        return self.m0 + self.payload

    def added_inertia(self) -> np.ndarray:
        """(B, 3) diagonal inertia added by the payload point masses, kg m^2."""
        r = self.r
        return self.payload[:, None] * (r @ r - r * r)[None, :]

    @property
    def has_pending(self) -> bool:
        return self._next < len(self.events)

    def pending_by(self, t: float, eps: float = 1e-12) -> bool:
        """True if an event with time <= t is still to be applied (what ``due(t)`` would apply)."""
        return self._next < len(self.events) and self.events[self._next][0] <= t + eps

    def due(self, t: float, eps: float = 1e-12) -> bool:
        """Apply every event with time <= t; True if the mass changed."""
        changed = False
        while self._next < len(self.events) and self.events[self._next][0] <= t + eps:
            self.payload = self.payload + self.events[self._next][1]
            self._next += 1
            changed = True
        return changed
