"""The shipped systems (issue 12): YAMLs, shapes, sets, boundary samplers, dynamics, closed forms.

Every dynamics check is against something computed independently of the system's ``drift``:
the energy of the undamped pendulum, the cart-pole's equations re-derived from its Lagrangian
(a 2x2 mass-matrix solve), the exact straight-line motion of the unicycle, and the closed forms
of :mod:`pirl_cli.systems.analytic` evaluated directly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import make_cfg
from hydra.utils import instantiate

import pirl_cli.config  # noqa: F401  (registers the config schema that conf/config.yaml needs)
from pirl_cli.systems import CartPole, Dubins, Interval, Pendulum, Reach1D, System, analytic
from pirl_cli.systems.planar import Planar

torch.set_num_threads(1)

# name: (class, state_dim, noise_dim, num_actions, dt, problem, periodic, state_names, sets)
EXPECTED = {
    "interval": (Interval, 1, 1, 5, 0.1, "safety", (), ["x"],
                 {"grid19": (19,), "grid99": (99,), "sample200": (200,)}),
    "reach1d": (Reach1D, 1, 1, 3, 0.1, "reach_avoid", (), ["x"],
                {"grid25": (25,), "grid121": (121,), "sample200": (200,)}),
    "pendulum": (Pendulum, 2, 2, 5, 0.1, "safety", (), ["theta", "omega"],
                 {"grid11": (11, 11), "grid101": (101, 101), "sample1000": (1000,)}),
    "dubins": (Dubins, 3, 3, 3, 0.1, "safety", (2,), ["x", "y", "psi"],
               {"slice_psi0": (21, 21), "slice_psi90": (21, 21), "slice_psi0_fine": (81, 81),
                "sample1000": (1000,)}),
    "dubins_reach": (Dubins, 3, 3, 3, 0.1, "reach_avoid", (2,), ["x", "y", "psi"],
                     {"slice_psi0": (21, 21), "slice_psi90": (21, 21),
                      "slice_psi0_fine": (81, 81), "sample1000": (1000,)}),
    "cartpole": (CartPole, 4, 2, 5, 0.02, "safety", (), ["x", "x_dot", "theta", "theta_dot"],
                 {"slice_theta": (21, 21), "slice_x": (21, 21), "sample1000": (1000,)}),
    "planar": (Planar, 2, 2, 25, 0.1, "safety", (), ["x", "y"],
               {"grid21": (21, 21), "grid81": (81, 81), "sample1000": (1000,)}),
}
NAMES = list(EXPECTED)


def build(name: str, *overrides: str) -> System:
    cfg = make_cfg(f"system={name}", *overrides)
    return instantiate(cfg.system)


@pytest.fixture(scope="module")
def systems() -> dict[str, System]:
    return {n: build(n) for n in NAMES}


def uniforms(n: int, k: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, k, generator=g, dtype=torch.float64)


# ------------------------------------------------------------------- YAMLs and sizes


@pytest.mark.parametrize("name", NAMES)
def test_yaml_instantiates_with_documented_sizes(systems, name):
    cls, n, w, A, dt, problem, periodic, names, sets = EXPECTED[name]
    s = systems[name]
    assert type(s) is cls and s.name == name
    m = 2 if name == "planar" else 1
    assert (s.state_dim, s.noise_dim, s.control_dim, s.num_actions) == (n, w, m, A)
    assert s.dt == dt and s.problem == problem and tuple(s.periodic) == periodic
    assert s.state_names == names
    assert s.omega_D.dim == n and s.omega_P.dim == n
    assert set(s.evaluation["sets"]) == set(sets)
    for key, shape in sets.items():
        es = s.eval_set(key)
        assert es.shape == shape and es.starts.shape == (math.prod(shape), n)
    critic, policy = s.eval_names()
    assert critic in sets and policy in sets
    # a grid of a 3-D/4-D system is a 2-D slice: the other coordinates fixed
    for key in sets:
        es = s.eval_set(key)
        if es.kind == "grid":
            assert len(es.dims) == min(n, 2)
    d = s.describe()
    assert d["name"] == name and d["dt"] == dt and d["state_dim"] == n
    assert (d.get("problem", "safety")) == problem


def test_defaults_match_the_yaml():
    """The class defaults and the YAML agree (a user building the class in Python gets the
    same system as `system=NAME`)."""
    for name in NAMES:
        s = build(name)
        direct = EXPECTED[name][0](**({"name": name, "problem": "reach_avoid"}
                                      if name == "dubins_reach" else {}))
        assert direct.describe() == s.describe(), name
        assert direct.evaluation == s.evaluation, name
        assert direct.omega_D.tolist() == s.omega_D.tolist(), name
        assert direct.omega_P.tolist() == s.omega_P.tolist(), name


@pytest.mark.parametrize("override,key,value", [
    ("system.sigma=0.5", "sigma", 0.5),
    ("system.control_noise=0.3", "control_noise", 0.3),
    ("system.L=2.0", "L", 2.0),
])
def test_interval_overrides_reach_describe(override, key, value):
    s = build("interval", override)
    assert s.describe()[key] == value
    if key == "L":  # the derived sets follow L
        assert s.omega_D.tolist() == [[-2.0, 2.0]]
        pts = s.lateral_points(uniforms(10, 2))
        assert torch.all(pts.abs() == 2.0)


@pytest.mark.parametrize("name,override,key", [
    ("reach1d", "system.target=1.5", "target"),
    ("pendulum", "system.b=0.0", "b"),
    ("pendulum", "system.theta_max=0.5", "theta_max"),
    ("dubins", "system.obstacle_radius=0.4", "obstacle_radius"),
    ("dubins_reach", "system.goal_radius=0.3", "goal_radius"),
    ("cartpole", "system.lqr_R=0.1", "lqr_R"),
    ("cartpole", "system.masspole=0.2", "masspole"),
])
def test_overrides_change_describe(systems, name, override, key):
    s = build(name, override)
    assert s.describe()[key] != systems[name].describe()[key]


def test_action_levels_from_the_torque_limit():
    p = build("pendulum", "system.u_max=3.0", "system.action_levels=3")
    assert p.actions.squeeze(-1).tolist() == [-3.0, 0.0, 3.0]
    c = build("cartpole")
    assert c.actions.squeeze(-1).tolist() == [-10.0, -5.0, 0.0, 5.0, 10.0]
    with pytest.raises(ValueError, match="outside"):
        Pendulum(actions=[-5.0, 5.0])  # beyond u_max = 4


def test_invalid_geometry_is_refused():
    with pytest.raises(ValueError, match="inside C"):
        Dubins(problem="reach_avoid", goal_center=(0.6, 0.0), goal_radius=0.3)
    with pytest.raises(ValueError, match="inside the box"):
        Dubins(obstacle_center=(1.8, 0.0))
    with pytest.raises(ValueError, match="sigma"):
        Interval(sigma=-1.0)
    with pytest.raises(ValueError, match="reach_avoid"):
        Reach1D(problem="safety")
    with pytest.raises(ValueError, match="lqr_Q"):
        CartPole(lqr_Q=(0.0, 0.0, 10.0, 0.3), lqr_R=0.003)  # x unweighted: no stable DARE


# ------------------------------------------------------------------- shapes


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("lead", [(7,), (3, 4)])
def test_drift_diffusion_step_shapes(systems, name, lead):
    s = systems[name]
    n, w = s.state_dim, s.noise_dim
    x = s.omega_P.from_unit(torch.rand(*lead, n, dtype=torch.float64))
    u = s.actions[torch.randint(s.num_actions, lead)]
    assert s.drift(x, u).shape == (*lead, n)
    sig = s.diffusion(x, u)
    assert sig.shape == (*lead, n, w)
    if s.sigma_diag is not None:
        assert torch.equal(sig, torch.diag_embed(s.sigma_diag).expand_as(sig))
    xi = torch.randn(*lead, w, dtype=torch.float64)
    x2 = s.step_euler(x, u, xi)
    ref = s.wrap(x + s.dt * s.drift(x, u)
                 + s.dt ** 0.5 * (sig @ xi.unsqueeze(-1)).squeeze(-1))
    assert x2.shape == (*lead, n)
    torch.testing.assert_close(x2, ref, rtol=0, atol=1e-12)
    assert s.nominal(x).shape == (*lead, s.control_dim) and s.nominal(x).dtype == x.dtype
    assert s.nominal(x.float()).dtype == torch.float32
    assert s.signed_distance(x).shape == lead
    # one action row broadcast against a batch, and float32
    torch.testing.assert_close(s.drift(x.float(), s.actions[:1].float()),
                               s.drift(x, s.actions[:1].expand(*lead, s.control_dim)).float())


def test_drift_is_differentiable_in_x(systems):
    for s in systems.values():
        x = s.omega_P.from_unit(torch.rand(5, s.state_dim, dtype=torch.float64))
        x.requires_grad_(True)
        f = s.drift(x, s.actions[:1].expand(5, s.control_dim))
        (g,) = torch.autograd.grad(f.sum(), x)
        assert torch.isfinite(g).all()


def test_cartpole_diffusion_only_on_velocities(systems):
    s = systems["cartpole"]
    sig = s.diffusion(torch.zeros(2, 4, dtype=torch.float64), s.actions[:2])
    expected = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.0], [0.0, 0.5]],
                            dtype=torch.float64)
    assert torch.equal(sig[0], expected) and s.sigma_diag is None


def test_constant_sigma_step_is_the_per_row_matrix_step(systems):
    """The step's one product ``xi sigma^T`` (``sigma_constant``) is the per-row
    ``sigma(x, u) xi`` bit for bit on cart-pole (one nonzero per row: each entry rounds once),
    so no Monte Carlo stream moves."""
    s = systems["cartpole"]
    g = torch.Generator().manual_seed(3)
    x = s.omega_P.from_unit(torch.rand(257, 4, generator=g, dtype=torch.float64))
    u = s.actions[torch.randint(len(s.actions), (257,), generator=g)]
    xi = torch.randn(257, 2, generator=g, dtype=torch.float64)
    per_row = (s.diffusion(x, u) @ xi.unsqueeze(-1)).squeeze(-1)
    want = s.wrap(x + s.dt * s.drift(x, u) + s.dt ** 0.5 * per_row)
    assert s.sigma_constant is not None
    assert torch.equal(s.step_euler(x, u, xi), want)


def test_interval_control_noise(systems):
    s = Interval(control_noise=0.5)
    assert s.sigma_diag is None and not s.has_closed_form
    x = torch.zeros(3, 1, dtype=torch.float64)
    u = torch.tensor([[0.0], [0.5], [1.0]], dtype=torch.float64)
    expected = 0.8 * torch.sqrt(1 + 0.5 * u[:, 0] ** 2)
    torch.testing.assert_close(s.diffusion(x, u)[:, 0, 0], expected)
    with pytest.raises(NotImplementedError, match="control_noise"):
        s.closed_form(1.0, x)
    base = systems["interval"]
    assert base.has_closed_form and torch.equal(base.sigma_diag, torch.tensor([0.8],
                                                                              dtype=torch.float64))


# ------------------------------------------------------------------- sets


def test_set_membership(systems):
    t = torch.tensor
    f64 = torch.float64
    iv = systems["interval"]
    assert iv.is_safe(t([[0.0], [0.999], [-0.999], [1.0], [-1.0], [1.5]], dtype=f64)).tolist() \
        == [True, True, True, False, False, False]
    r = systems["reach1d"]
    x = t([[-1e3], [0.0], [1.999], [2.0], [5.0]], dtype=f64)
    assert r.is_safe(x).all() and not r.has_lateral
    assert r.in_target(x).tolist() == [False, False, False, True, True]
    p = systems["pendulum"]
    assert p.is_safe(t([[0.0, 50.0], [0.59, 0.0], [0.6, 0.0], [-0.61, 0.0]], dtype=f64)
                     ).tolist() == [True, True, False, False]
    d = systems["dubins"]
    x = t([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.3, 0.3, 1.0], [0.4, 0.4, 1.0],
           [2.0, 0.0, 0.0], [1.9, -1.9, 3.0], [0.0, -2.1, 0.0]], dtype=f64)
    assert d.is_safe(x).tolist() == [True, False, False, True, False, True, False]
    assert not d.in_target(x).any()  # safety: no target
    dr = systems["dubins_reach"]
    x = t([[1.25, 0.0, 2.0], [1.55, 0.0, 0.0], [1.65, 0.0, 0.0], [1.25, 0.36, 0.0]],
          dtype=f64)
    assert dr.in_target(x).tolist() == [True, True, False, False]
    assert dr.is_safe(x).all()
    c = systems["cartpole"]
    tm = c.theta_max
    x = t([[0.0, 9.0, 0.0, -9.0], [2.39, 0.0, tm - 1e-9, 0.0], [2.4, 0.0, 0.0, 0.0],
           [0.0, 0.0, -tm, 0.0]], dtype=f64)
    assert c.is_safe(x).tolist() == [True, True, False, False]


def test_signed_distances_are_distances(systems):
    """Inside C the signed distance is the Euclidean distance to the unsafe set (checked on
    points whose nearest unsafe point is known)."""
    d = systems["dubins"]
    x = torch.tensor([[1.0, 0.0, 0.0], [1.9, 1.0, 0.0], [0.0, 0.75, 0.0], [0.0, 0.2, 0.0]],
                     dtype=torch.float64)
    torch.testing.assert_close(d.signed_distance(x),
                               torch.tensor([0.5, 0.1, 0.25, -0.3], dtype=torch.float64))
    dr = systems["dubins_reach"]
    torch.testing.assert_close(dr.target_distance(x[:1]),
                               torch.tensor([0.35 - 0.25], dtype=torch.float64))


def test_dp_sees_box_safe_sets(systems):
    from pirl_cli.truth.dp import safe_box

    assert safe_box(systems["interval"]) == [[-1.0, 1.0]]
    assert safe_box(systems["pendulum"]) == [[-0.6, 0.6], [-math.inf, math.inf]]
    assert safe_box(systems["reach1d"]) == [[-math.inf, math.inf]]


# ------------------------------------------------------------------- boundary samplers


@pytest.mark.parametrize("name", ["interval", "pendulum", "dubins", "dubins_reach", "cartpole",
                                  "planar"])
def test_lateral_points_on_the_boundary(systems, name):
    s = systems[name]
    assert s.has_lateral
    n = s.state_dim
    u = uniforms(4000, n + 1)
    before = torch.random.get_rng_state()
    pts = s.lateral_points(u)
    assert torch.equal(torch.random.get_rng_state(), before)  # no draw of its own
    assert pts.shape == (4000, n)
    assert s.signed_distance(pts).abs().max() <= 1e-6
    assert torch.equal(pts, s.lateral_points(u.clone()))  # the same u, the same points
    assert not torch.equal(pts, s.lateral_points(uniforms(4000, n + 1, seed=1)))
    # float32 uniforms (the trainer's dtype) land on the boundary too
    p32 = s.lateral_points(u.float())
    assert p32.dtype == torch.float32
    assert s.signed_distance(p32.double()).abs().max() <= 1e-6
    for i in s.periodic:
        assert bool(((pts[:, i] >= -math.pi) & (pts[:, i] < math.pi)).all())
    # leading dimensions (members x points) are kept, point by point
    assert torch.equal(s.lateral_points(u.reshape(8, 500, n + 1)), pts.reshape(8, 500, n))


def test_dubins_lateral_points_cover_the_boundary_by_arc_length(systems):
    s = systems["dubins"]
    pts = s.lateral_points(uniforms(20000, 4))
    on_circle = (torch.hypot(pts[:, 0], pts[:, 1]) - 0.5).abs() < 1e-9
    faces = [pts[:, 0] == -2.0, pts[:, 0] == 2.0, pts[:, 1] == -2.0, pts[:, 1] == 2.0]
    total = 4 * 4.0 + 2 * math.pi * 0.5
    assert abs(on_circle.double().mean().item() - math.pi / total) < 0.02
    for f in faces:
        assert abs(f.double().mean().item() - 4.0 / total) < 0.02
    # psi uniform on [-pi, pi), positions uniform along a face
    assert abs(pts[:, 2].mean().item()) < 0.1
    along = pts[faces[1], 1]
    assert along.min() < -1.9 and along.max() > 1.9 and abs(along.mean().item()) < 0.1
    # the unused uniform u[..., 3] does not matter
    u = uniforms(100, 4)
    u2 = u.clone()
    u2[:, 3] = 0.5
    assert torch.equal(s.lateral_points(u), s.lateral_points(u2))


@pytest.mark.parametrize("name", ["reach1d", "dubins_reach"])
def test_target_points_on_the_target_boundary(systems, name):
    s = systems[name]
    assert s.reach and s.has_target_points
    u = uniforms(2000, s.state_dim + 1)
    pts = s.target_points(u)
    assert pts.shape == (2000, s.state_dim)
    assert s.target_distance(pts).abs().max() <= 1e-6
    assert s.is_safe(pts).all()  # T lies inside C
    assert torch.equal(pts, s.target_points(u.clone()))
    assert torch.equal(s.target_points(u.reshape(4, 500, -1)), pts.reshape(4, 500, -1))
    assert s.target_distance(s.target_points(u.float()).double()).abs().max() <= 1e-6


def test_safety_systems_have_no_target(systems):
    for name in ("interval", "pendulum", "dubins", "cartpole"):
        assert not systems[name].has_target_points
    with pytest.raises(NotImplementedError):
        systems["dubins"].target_points(uniforms(3, 4))


# ------------------------------------------------------------------- periodic coordinates


def test_dubins_wraps_psi(systems):
    s = systems["dubins"]
    x = torch.tensor([[0.0, 1.0, math.pi - 0.05], [0.0, 1.0, -math.pi + 0.05]],
                     dtype=torch.float64)
    u = torch.tensor([[2.0], [-2.0]], dtype=torch.float64)  # turning across +-pi
    x2 = s.step_euler(x, u, torch.zeros(2, 3, dtype=torch.float64))
    torch.testing.assert_close(x2[:, 2], torch.tensor([-math.pi + 0.15, math.pi - 0.15],
                                                      dtype=torch.float64))
    big = torch.tensor([[0.0, 0.0, 7.0], [0.0, 0.0, -7.0], [0.0, 0.0, math.pi]],
                       dtype=torch.float64)
    w = s.wrap(big)[:, 2]
    torch.testing.assert_close(w, torch.tensor([7.0 - 2 * math.pi, -7.0 + 2 * math.pi,
                                                -math.pi], dtype=torch.float64))
    # the dynamics and the sets are 2 pi periodic in psi
    x = s.omega_P.from_unit(uniforms(50, 3))
    shifted = x + torch.tensor([0.0, 0.0, 2 * math.pi], dtype=torch.float64)
    a = s.actions[:1].expand(50, 1)
    torch.testing.assert_close(s.drift(x, a), s.drift(shifted, a))
    torch.testing.assert_close(s.signed_distance(x), s.signed_distance(shifted))


# ------------------------------------------------------------------- dynamics


def test_pendulum_energy_conserved_to_euler_order():
    """Undamped, unforced, noiseless: ``omega^2/2 + (g/l) cos(theta)`` is conserved by the flow;
    explicit Euler changes it by O(dt) over a fixed time (the error halves with dt)."""
    errs = []
    for dt in (2e-3, 1e-3):
        s = Pendulum(dt=dt, b=0.0, sigma=(0.0, 0.0))
        x = torch.tensor([[0.3, 0.0], [0.1, 0.5], [-0.2, -1.0]], dtype=torch.float64)
        e0 = s.energy(x)
        u = torch.zeros(3, 1, dtype=torch.float64)
        xi = torch.zeros(3, 2, dtype=torch.float64)
        for _ in range(round(0.5 / dt)):
            x = s.step_euler(x, u, xi)
        errs.append((s.energy(x) - e0).abs().max().item())
    assert errs[1] < 0.02 * 10.0  # small relative to g/l
    assert 1.7 < errs[0] / errs[1] < 2.3  # first order


def test_pendulum_dynamics_by_hand():
    s = Pendulum(g=9.0, l=2.0, m=0.5, b=0.3)
    x = torch.tensor([[0.4, -1.2]], dtype=torch.float64)
    u = torch.tensor([[1.5]], dtype=torch.float64)
    acc = 9.0 / 2.0 * math.sin(0.4) - 0.3 * (-1.2) + 1.5 / (0.5 * 4.0)
    torch.testing.assert_close(s.drift(x, u), torch.tensor([[-1.2, acc]], dtype=torch.float64))
    # saturated PD: pushes back towards upright, within the torque limit
    nx = torch.tensor([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0], [0.01, 0.0]], dtype=torch.float64)
    un = s.nominal(nx)[:, 0]
    assert un[0] == -s.u_max and un[1] == s.u_max and un[2] == 0 and -s.u_max < un[3] < 0


def _cartpole_lagrangian(x, force, M=1.0, m=0.1, l=0.5, g=9.8):
    """``(x_acc, theta_acc)`` from the Lagrangian of a cart and a uniform rod (half-length l,
    centre (x + l sin th, l cos th), inertia m l^2 / 3 about the centre): the mass matrix
    ``[[M + m, m l cos th], [m l cos th, 4/3 m l^2]]`` times the accelerations equals
    ``[F + m l th_dot^2 sin th, m g l sin th]``."""
    th, thd = x[2], x[3]
    mass = np.array([[M + m, m * l * math.cos(th)], [m * l * math.cos(th), 4 / 3 * m * l * l]])
    rhs = np.array([force + m * l * thd * thd * math.sin(th), m * g * l * math.sin(th)])
    return np.linalg.solve(mass, rhs)


def test_cartpole_equations_against_the_lagrangian(systems):
    s = systems["cartpole"]
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(-2, 2, 12), rng.uniform(-2, 2, 12),
                              rng.uniform(-1.2, 1.2, 12), rng.uniform(-3, 3, 12)])
    forces = rng.uniform(-10, 10, 12)
    f = s.drift(torch.as_tensor(states), torch.as_tensor(forces)[:, None]).numpy()
    for i in range(12):
        xa, ta = _cartpole_lagrangian(states[i], forces[i])
        np.testing.assert_allclose(f[i], [states[i, 1], xa, states[i, 3], ta], rtol=1e-12,
                                   atol=1e-12)
    # a heavier pole, a longer one, another gravity: the parameters reach the equations
    s2 = CartPole(masscart=2.0, masspole=0.5, length=0.8, gravity=9.0)
    f2 = s2.drift(torch.as_tensor(states[:1]), torch.as_tensor(forces[:1])[:, None]).numpy()
    np.testing.assert_allclose(f2[0, [1, 3]], _cartpole_lagrangian(states[0], forces[0], 2.0,
                                                                   0.5, 0.8, 9.0), rtol=1e-12)


def test_cartpole_linearisation_by_hand(systems):
    s = systems["cartpole"]
    A, B = s.linearisation()
    M, m, l, g = 1.0, 0.1, 0.5, 9.8
    D = l * (4 / 3 - m / (M + m))
    np.testing.assert_allclose(A[3, 2], g / D, rtol=1e-12)
    np.testing.assert_allclose(A[1, 2], -m * l * g / ((M + m) * D), rtol=1e-12)
    np.testing.assert_allclose(B[3, 0], -1 / ((M + m) * D), rtol=1e-12)
    np.testing.assert_allclose(B[1, 0], 1 / (M + m) + m * l / ((M + m) ** 2 * D), rtol=1e-12)
    # the discrete closed loop is stable
    Ad, Bd = np.eye(4) + s.dt * A, s.dt * B
    assert np.abs(np.linalg.eigvals(Ad - Bd @ s.K.numpy()[None])).max() < 1


def test_dubins_straight_line_is_exact(systems):
    s = systems["dubins"]
    x0 = torch.tensor([[-1.0, 0.5, 0.7], [0.3, -1.2, -2.5]], dtype=torch.float64)
    u = torch.zeros(2, 1, dtype=torch.float64)
    x = x0
    for _ in range(7):
        x = s.step_euler(x, u, torch.zeros(2, 3, dtype=torch.float64))
    t = 7 * s.dt
    expected = torch.stack((x0[:, 0] + t * torch.cos(x0[:, 2]), x0[:, 1] + t * torch.sin(x0[:, 2]),
                            x0[:, 2]), -1)
    torch.testing.assert_close(x, expected, rtol=0, atol=1e-14)
    # a turn changes only the heading's rate
    f = s.drift(x0, torch.full((2, 1), 2.0, dtype=torch.float64))
    assert torch.equal(f[:, 2], torch.full((2,), 2.0, dtype=torch.float64))


# ------------------------------------------------------------------- closed forms


def test_interval_closed_form_is_analytic(systems):
    s = systems["interval"]
    x = torch.linspace(-1.2, 1.2, 41, dtype=torch.float64)[:, None]
    for t in (0.1, 1.0, 2.0):
        ref = analytic.interval_safety(t, x[:, 0].numpy(), u_max=1.0, sigma=0.8)
        np.testing.assert_array_equal(s.closed_form(t, x).numpy(), ref)
    s2 = build("interval", "system.sigma=0.5", "system.actions=[-2.0,0.0,2.0]")
    np.testing.assert_array_equal(s2.closed_form(2.0, x).numpy(),
                                  analytic.interval_safety(2.0, x[:, 0].numpy(), 2.0, 0.5))


def test_reach1d_closed_form_is_first_passage(systems):
    s = systems["reach1d"]
    x = torch.linspace(-4.0, 3.0, 29, dtype=torch.float64)[:, None]
    ref = analytic.first_passage_probability(2.0, x[:, 0].numpy(), 2.0, mu=1.0, sigma=1.0)
    np.testing.assert_array_equal(s.closed_form(2.0, x).numpy(), ref)
    xs = x[:, 0].numpy()
    d = 2.0 - xs
    by_hand = np.where(d <= 0, 1.0, np.vectorize(
        lambda d: 0.5 * math.erfc((d - 2) / 2) + math.exp(2 * d) * 0.5 * math.erfc((d + 2) / 2)
    )(d))
    np.testing.assert_allclose(ref, by_hand, rtol=1e-9, atol=1e-12)
    assert abs(ref[0] - 0.0036) < 5e-4 and ref[-1] == 1.0  # spans 0 to 1 over omega_D


# ------------------------------------------------------------------- baselines


def _mc_safety(s: System, starts: torch.Tensor, n_steps: int, paths: int, seed: int = 0):
    """Fraction of paths with X_0..X_N in C under ``s.nominal`` (Euler chain)."""
    g = torch.Generator().manual_seed(seed)
    x = starts.repeat_interleave(paths, 0)
    alive = s.is_safe(x)
    for _ in range(n_steps):
        xi = torch.randn(x.shape[0], s.noise_dim, generator=g, dtype=x.dtype)
        x = s.step_euler(x, s.nominal(x), xi)
        alive &= s.is_safe(x)
    return alive.double().reshape(-1, paths).mean(1)


def test_lqr_keeps_the_cartpole_up(systems):
    s = systems["cartpole"]
    g = torch.Generator().manual_seed(3)
    starts = (torch.rand(50, 4, generator=g, dtype=torch.float64) * 2 - 1) * 0.05
    p = _mc_safety(s, starts, 100, paths=20)  # 2 s
    assert p.mean() > 0.98 and p.min() >= 0.85  # measured: 1.0 (SYSTEMS.md: 0.9993)
    # the controller stays within the force limit and pushes under a falling pole
    u = s.nominal(torch.tensor([[0.0, 0.0, 0.2, 0.0], [0.0, 0.0, 0.01, 0.0]],
                               dtype=torch.float64))[:, 0]
    assert u[0] == 10.0 and 0 < u[1] < 10.0
    # no control at all: the pole falls within 2 s from every start
    zero = CartPole()
    zero.nominal = lambda x: torch.zeros(*x.shape[:-1], 1, dtype=x.dtype)
    assert _mc_safety(zero, starts[:10], 100, paths=5).max() < 0.2


def test_pendulum_spans_zero_to_one(systems):
    """Under the nominal PD: ~1 upright, ~0 where the torque cannot hold the pendulum."""
    s = systems["pendulum"]
    starts = torch.tensor([[0.0, 0.0], [0.1, -0.3], [0.5, 0.8], [0.3, 1.5]],
                          dtype=torch.float64)
    p = _mc_safety(s, starts, 20, paths=200)
    assert p[0] > 0.98 and p[1] > 0.95 and p[2] < 0.05 and p[3] < 0.05


def test_dubins_baselines_run(systems):
    for name in ("dubins", "dubins_reach"):
        s = systems[name]
        u = s.nominal(s.omega_P.from_unit(uniforms(100, 3)))
        assert u.shape == (100, 1)
        assert set(u[:, 0].tolist()) <= set(s.actions[:, 0].tolist())


@pytest.mark.parametrize("overrides", [{}, {"masspole": 0.2, "length": 0.7, "sigma": (0.3, 0.9),
                                             "dt": 0.05, "gravity": 9.81}])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cartpole_fused_step_is_the_reference_step(overrides, dtype):
    """``CartPole.step_euler`` (the fused hot path) equals ``System.step_euler`` (``x + dt
    drift + sqrt(dt) xi sigma^T``) bit for bit, on a flat batch and on ``[K, B, n]`` rows, at
    states across omega_P and beyond it (large angles and rates)."""
    s = CartPole(**overrides)
    g = torch.Generator().manual_seed(11)
    for shape in ((1031,), (3, 65)):
        x = s.omega_P.from_unit(torch.rand(*shape, 4, generator=g, dtype=torch.float64))
        x = (x * (1 + 4 * torch.rand(*shape, 1, generator=g, dtype=torch.float64))).to(dtype)
        u = s.actions.to(dtype)[torch.randint(len(s.actions), shape, generator=g)]  # [..., 1]
        xi = torch.randn(*shape, 2, generator=g, dtype=dtype)
        got, want = s.step_euler(x, u, xi), System.step_euler(s, x, u, xi)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert torch.equal(got, want)
