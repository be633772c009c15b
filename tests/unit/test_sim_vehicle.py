"""Vehicle file: derived quantities, payload, and one-line errors naming the file and field."""

import numpy as np
import pytest

from ddbench import GRAVITY
from ddbench.errors import ConfigError
from ddbench.sim.vehicle import VEHICLE_DIR, load_vehicle


def test_iris_derived_quantities():
    v = load_vehicle("iris")
    assert v.mass == pytest.approx(1.545)
    assert v.hover_omega == pytest.approx(805.5, abs=0.1)          # REFERENCE §1.1
    assert v.thrust_to_weight == pytest.approx(1.86, abs=0.01)
    assert v.hover_thrust == pytest.approx(1.545 * GRAVITY)
    # the mixer inverts the allocation: hover thrust with zero moment -> equal rotor thrusts m g / 4
    Ti = v.allocation_pinv @ np.array([v.hover_thrust, 0, 0, 0])
    np.testing.assert_allclose(Ti, v.hover_thrust / 4, rtol=1e-12)


def test_payload_raises_hover_thrust_by_mg():
    v = load_vehicle()
    vp = v.with_payload(0.8)
    assert vp.hover_thrust - v.hover_thrust == pytest.approx(0.8 * GRAVITY, rel=1e-12)
    vo = v.with_payload(0.5, offset=(0.0, 0.0, -0.1))
    np.testing.assert_allclose(np.array(vo.inertia) - np.array(v.inertia), [0.005, 0.005, 0.0], atol=1e-12)


def _write(tmp_path, text_edit):
    src = (VEHICLE_DIR / "iris.toml").read_text()
    p = tmp_path / "bad.toml"
    p.write_text(text_edit(src))
    return p


@pytest.mark.parametrize("edit, field", [
    (lambda s: s.replace("mass = 1.545", "mass = -1.0"), "mass"),
    (lambda s: s.replace("k_f = 5.84e-6", ""), "k_f"),
    (lambda s: s.replace('name = "iris"', 'name = "iris"\nmass_kg = 3'), "mass_kg"),
    (lambda s: s.replace("omega_max = 1100.0", "omega_max = 700.0"), "thrust-to-weight"),
    (lambda s: s.replace("inertia = [0.029125, 0.029125, 0.055225]", "inertia = [0.0, 0.029, 0.05]"), "inertia"),
])
def test_bad_vehicle_files_give_one_line_errors(tmp_path, edit, field):
    p = _write(tmp_path, edit)
    with pytest.raises(ConfigError) as ei:
        load_vehicle(str(p))
    msg = str(ei.value)
    assert "\n" not in msg
    assert str(p) in msg and field in msg


def test_unknown_vehicle_name_lists_known():
    with pytest.raises(ConfigError, match="iris"):
        load_vehicle("no-such-drone")
