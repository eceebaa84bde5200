import numpy as np
import pytest

from cosim.baseline import bryson_weights, default_state_max, design_baseline, design_lqr, linearize_fmu
from cosim.errors import ScenarioError
from cosim.scenario import BaselineConfig, Limiter, PlantConfig, ValidationConfig

# plants.md, HydraulicDrive with p in MPa
A_HD = np.array([
    [-20.0, 0.0, 0.0, 0.0],
    [5833.3, -3.5, -11.14, 0.0],
    [0.0, 6.366, -0.1, 0.0],
    [0.0, 0.0, 1.0, 0.0],
])
B_HD = np.array([[1.2], [0.0], [0.0], [0.0]])
K_PLANTS_MD = np.array([[55.74, 0.4566, 0.8879, 6.524]])
STATES = ("gamma", "p", "omega", "phi")


def _a_from_parameters():
    """A of plants.md's equations from its parameter table, p in MPa."""
    E, V, G, q, L, J, b = 1.4e9, 0.8e-3, 3.333e-3, 6.366e-6, 2.0e-12, 1.0, 0.1
    c = E / V / 1e6
    return np.array([
        [-1 / 0.05, 0, 0, 0],
        [c * G, -c * L * 1e6, -c * q, 0],
        [0, q * 1e6 / J, -b / J, 0],
        [0, 0, 1, 0],
    ])


def _plant(**kw):
    base = dict(
        fmu="HydraulicDrive", inputs=("u",), states=STATES, outputs=("phi",),
        input_min=(-10.0,), input_max=(10.0,), ts=0.01,
        limiters=(Limiter("gamma_limited", "gamma", -0.3, 0.3, "gamma_limited"),
                  Limiter("p_limited", "p", -20.0, 20.0, "p_limited")))
    base.update(kw)
    return PlantConfig(**base)


def test_lqr_gain_reproduces_plants_md():
    q, r = bryson_weights([0.3, 20.0, 50.0, 1.0], [10.0])
    design = design_lqr(A_HD, B_HD, 0.01, q, r)
    # plants.md prints K to 4 significant digits: half a unit in the 4th digit is <= 1.1e-3 relative
    np.testing.assert_allclose(design.K, K_PLANTS_MD, rtol=1.1e-3)
    assert np.all(np.abs(design.poles) < 1.0)


def test_zoh_discretization_matches_matrix_exponential():
    from scipy.linalg import expm

    q, r = bryson_weights([0.3, 20.0, 50.0, 1.0], [10.0])
    design = design_lqr(A_HD, B_HD, 0.01, q, r)
    m = np.zeros((5, 5))
    m[:4, :4], m[:4, 4:] = A_HD * 0.01, B_HD * 0.01
    e = expm(m)
    # both are matrix exponentials in double precision
    np.testing.assert_allclose(design.ad, e[:4, :4], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(design.bd, e[:4, 4:], rtol=1e-9, atol=1e-12)


def test_default_bryson_maxima_come_from_limiters_and_test_case():
    val = ValidationConfig(initial_state=(0.0, 0.0, 50.0, 1.0))
    np.testing.assert_array_equal(default_state_max(_plant(), val), [0.3, 20.0, 50.0, 1.0])
    with pytest.raises(ScenarioError, match="omega"):
        default_state_max(_plant(), ValidationConfig(initial_state=(0.0, 0.0, 0.0, 1.0)))


def test_design_baseline_given_model_and_explicit_weights():
    given = BaselineConfig(linear_model="given", a=tuple(map(tuple, A_HD)), b=tuple(map(tuple, B_HD)))
    val = ValidationConfig(initial_state=(0.0, 0.0, 50.0, 1.0))
    design = design_baseline(_plant(), given, val)
    np.testing.assert_allclose(design.K, K_PLANTS_MD, rtol=1.1e-3)
    # explicit q/r override Bryson: a heavier phi weight gives a larger phi gain
    heavy = BaselineConfig(linear_model="given", a=given.a, b=given.b,
                           q=(1 / 0.09, 1 / 400, 1 / 2500, 10.0), r=(0.01,))
    assert design_baseline(_plant(), heavy, val).K[0, 3] > design.K[0, 3]


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_linearized_hydraulic_drive_fmu_matches_plants_md(fmi_version):
    from cosim.plants import resolve_fmu

    path = resolve_fmu("HydraulicDrive", fmi_version=fmi_version)
    a, b = linearize_fmu(path, STATES, ("u",))
    # plants.md's rounded coefficients (5833.3, 11.14) to their rounding
    np.testing.assert_allclose(a, A_HD, rtol=1e-4, atol=1e-9)
    # the exact coefficients from the parameter table: central differences of a linear model are
    # exact up to rounding (~1e-9 relative at a step of 1e-6)
    np.testing.assert_allclose(a, _a_from_parameters(), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(b, B_HD, rtol=1e-7, atol=1e-9)


def test_linearize_names_unknown_state():
    from cosim.plants import resolve_fmu

    path = resolve_fmu("HydraulicDrive", fmi_version=2)
    with pytest.raises(ScenarioError, match="plant.states"):
        linearize_fmu(path, ("gamma", "p", "omegaa", "phi"), ("u",))
