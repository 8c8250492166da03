"""Exact maximal safety (or reach-avoid) probability of the discrete-time chain by backward DP
(docs/design.md §5 and §9.1).

For a system with state dimension <= 3 and a finite action set (its ``actions``, or with
:func:`with_control_grid` a grid of ``L`` values per input over its control box: the
continuous-control optimum up to that grid, ``pirl solve control_levels=L``), :func:`solve`
computes

    safety:       V_0 = 1[x in C],  V_{n+1}(x) = 1[x in C] max_a E[V_n(x')]
    reach-avoid:  V_0 = 1[x in T],  V_{n+1}(x) = 1[x in T] + 1[x in C \\ T] max_a E[V_n(x')]

(``V_N = Psi*(N dt, .)``) for the chain ``x' = m(x, a) + sqrt(dt) sigma(x, a) xi``, periodic
coordinates wrapped into ``[-pi, pi)``, with the mean

* ``integrator="euler"``: ``m = x + dt f(x, a)`` (one Euler--Maruyama step, the training
  environment and Monte Carlo with ``integrator="euler"``);
* ``integrator="rk4"``: ``m = Phi_dt(x, a)``, the flow of ``dx/dt = f(x, a)`` over ``dt`` at the
  *constant* action ``a`` by ``substeps`` classical RK4 substeps, then the noise increment added
  once. (Monte Carlo's ``rk4`` re-evaluates a feedback policy at every RK stage, so for a
  feedback policy the two chains differ slightly within a step.)

Modules: :mod:`.controls` (control grids over the box), :mod:`.sets` (the safe set's bounding
box, a half-space target, curved parts as dual-cell fractions), :mod:`.grid` (axes and their
ends, default box and resolution, interpolation), :mod:`.chain` (the step's mean and noise
structure), :mod:`.gaussian` (the exact smoothing and Gauss--Hermite), :mod:`.solver` (settings
and the recursion), :mod:`.solution` (:class:`DPSolution`), :mod:`.storage` (HDF5 and the
cache), :mod:`.convergence` (the refinement report).

Representation
--------------
``V_n(x) = 1[x in T] + 1[x in C \\ T] I[g_n](x)``, ``I`` the piecewise-multilinear interpolant on
a tensor grid and ``g_n = max_a E[V_{n-1}(x')]`` continuous (``DPSolution.V`` holds ``g_n``).

* The bounding box of ``C`` has grid nodes *exactly on its faces*, so the jump of ``V_n`` to 0
  there is resolved exactly, never smeared over a cell (node values on ``dC`` are limits from
  inside). A half-space target ``T = {x_i >= c}`` (reach1d's ``x >= 2``) is a grid end too: the
  node at ``c`` holds the limit from outside ``T`` and a virtual node of value 1 carries the
  half-line beyond, so its jump is exact as well.
* Along an axis on which ``C`` is unbounded the grid ends at a box (default: the hull of
  ``omega_D`` and ``omega_P`` stretched by 2 about its centre, ``x1 in [-3, 3]`` on ``beard``)
  and ``I`` is extended *constantly* beyond it; :func:`convergence_report` checks that widening
  the box does not matter. For reach-avoid, the side opposite a target face is cut where the
  reach probability is provably below ``1e-10`` (:func:`~.solver.reach_truncation`: first
  passage of the fastest drift; reach1d at ``tau = 2``: ``x >= -9.11``), saved in
  ``settings["truncation"]``.
* A periodic coordinate (``system.periodic``, dubins' ``psi``) has ``K`` nodes ``-pi + 2 pi k
  / K`` (no duplicated endpoint), a periodic interpolant (across the seam) and, in the exact
  scheme, the wrapped Gaussian (the sum over the images ``2 pi m``).
* Curved parts of ``C`` (dubins' obstacle disc) and of ``T`` (a goal disc) cannot carry nodes.
  They enter the expectation through dual-cell volume fractions (:mod:`.sets`): node ``k`` gets
  ``a_k = |cell_k cap T| / |cell_k|`` and ``c_k = |cell_k cap (C \\ T)| / |cell_k|`` and the DP
  smooths the interpolant of ``a + c g`` exactly. This keeps the volumes of the sets (the
  trapezoid rule of the fractions is exact), so the error of representing the jump at a curved
  boundary is second order in ``h``, not the first order of the indicator at the nodes;
  :func:`convergence_report` measures it, Monte Carlo of the greedy policy checks it. Where
  the grid is coarse against the noise (exact scheme, ``h_i > s_i / 4`` on an axis the curved
  part depends on), the table the DP smooths is *sub-cell refined* (issue 19):
  ``settings["curved"]["refine"] = r`` per axis, the node values interpolated onto the ``r``
  times finer nested grid and multiplied there by the fine cells' fractions
  (:func:`~.solver.smoothing_grid`), which equals the coarse interpolant away from the
  boundary and puts the jump on cells ``r`` times smaller (dubins: ``[3, 3, 1]``).
* Values at a point (:meth:`DPSolution.value`) with the system: one DP step taken at the point
  (``max_a E[V_{n-1}(x')]``, the greedy policy's own q-values; at nodes the node value), so
  between nodes there is no interpolation error of ``g_n``, which near ``dC`` and ``dT``
  (where ``g`` bends) was the largest error left; the exact indicators apply at the point.
  Without a system: the interpolant. :func:`boundary_sets` names states near every kind of
  boundary; ``pirl solve convergence=true`` checks there that the DP is not below Monte Carlo
  of its own greedy policy (docs/systems/GROUND_TRUTH.md).
* The node values are corrected for the bias of the interpolant before smoothing
  (:func:`~.tables.sharpen`: ``g - sum_i D_i g / 12``; the hat basis acts like extra noise of
  variance ``h_i^2 / 6``), ``settings["sharpen"]``: in the exact scheme on every grid (issue 19
  item 5: the bias is ``O(h^2)`` and low next to every wall, where ``g`` is concave; on beard's
  default grid it was up to 2.6e-4, corrected 2.2e-7 against the Richardson extrapolation,
  docs/systems/GROUND_TRUTH.md), in the Gauss--Hermite scheme where some spacing ``h_i > s_i /
  4``. Measured on dubins_reach (N = 5): it halves the error against Monte Carlo at a given grid.

Scheme ``"exact"`` (used when ``sigma`` is constant and diagonal: beard, interval, reach1d,
pendulum, dubins)
---------------------------------------------------------------------------------------------
The noise is then independent per axis with standard deviation ``s_i``, so
``E[V_n(x')] = S_n(m(x, a))`` with ``S_n = V_n * N(0, diag(s^2))``, a Gaussian smoothing. For
the piecewise-linear ``V_n`` the smoothing of each 1-D hat (tent) basis function has a closed
form in the normal cdf/pdf, so ``S_n`` is computed *exactly* (no quadrature, no truncation of the
Gaussian) on a fine tensor grid ``z`` of means (spacing ``s_i / zfactor``, reaching ``8 s_i``
beyond the grid, where ``S_n`` is constant along unbounded axes and 0 beyond faces of ``C`` up to
``1e-15``; periodic axes: one period) as a sequence of dense matrix products, one per axis.
``S_n`` is a Gaussian smoothing, hence analytic: ``|d^4 S / dz_i^4| <= TV_i(V_n) max|phi'''| /
s_i^4`` (``TV_i <= 2`` along a line for a box ``C``, twice that across an obstacle;
``max|phi'''| = 1.38``), and it is
evaluated at the means ``m(x, a)`` by 4-point (cubic) Lagrange interpolation on ``z``, error
per axis ``<= 9/384 h_z^4 max|S''''| = 9/384 * 2 * 1.38 / zfactor^4``, i.e. ``<= 1.6e-5`` at
the default ``zfactor = 8`` (a worst case: ~3e-6 is seen, and doubling ``zfactor`` moves grid
means by ~1e-9). A z table above ``2^24`` entries lowers ``zfactor`` (not below 4, bound 2.5e-4;
saved in the settings: dubins runs at 4). An axis without noise (``s_i = 0``) is evaluated
exactly by the linear interpolant and the indicator. The remaining discretisation error is the
linear interpolation error of ``g_n`` between nodes (``O(h^2)``) and, for curved sets, their
representation (``O(h^2)``, see above), both measured by :func:`convergence_report`.

Control-dependent noise (``sigma(x, a) = sigma(a)`` diagonal-like, constant in ``x``: interval's
and planar's ``control_noise``): still the exact scheme, one smoothing per distinct noise level
``s_a`` (``E[V_n(x')] = (V_n * N(0, diag(s_a^2)))(m(x, a))``, :func:`~.solver.action_groups`),
the levels saved in ``settings["action_noise"]`` and the default grid and ``noise_std`` set by
the smallest level per axis. (Before, such a system fell back to Gauss--Hermite, whose error at
``dC`` was ~4e-2 in the mean on interval.)

Scheme ``"gauss-hermite"`` (any ``sigma``)
------------------------------------------
``E[V_n(x')] ~ sum_k w_k V_n(m + sqrt(dt) sigma(x, a) z_k)`` with a tensor Gauss--Hermite rule of
``gh_order`` points per noise dimension and ``V_n`` the interpolant of the node table (ends,
periodic axes and fractions applied). Less accurate near ``dC``: the rule integrates the jump of
``V_n`` at the boundary only to ``O(1/gh_order)``, i.e. errors of a few percent at states within
a noise scale of ``dC``.
"""

from __future__ import annotations

from pirl_cli.truth.dp.chain import INTEGRATORS
from pirl_cli.truth.dp.controls import control_grid, controls_of, with_control_grid
from pirl_cli.truth.dp.convergence import boundary_sets, convergence_report, report_sets, step_reach
from pirl_cli.truth.dp.gaussian import hat_expectations, periodic_hat_expectations
from pirl_cli.truth.dp.grid import default_box, default_resolution
from pirl_cli.truth.dp.sets import fractions, safe_box, target_face
from pirl_cli.truth.dp.settings import DPSettings
from pirl_cli.truth.dp.solution import DPSolution, Policy
from pirl_cli.truth.dp.solver import (
    SCHEME_VERSION,
    SCHEMES,
    reach_truncation,
    resolve,
    resolve_settings,
    solve,
)
from pirl_cli.truth.dp.storage import load_solution, save_solution, settings_key, solve_cached

__all__ = [
    "INTEGRATORS", "SCHEMES", "SCHEME_VERSION", "DPSettings", "DPSolution", "Policy",
    "boundary_sets",
    "control_grid",
    "controls_of", "convergence_report", "default_box", "default_resolution", "fractions",
    "hat_expectations", "load_solution", "periodic_hat_expectations", "reach_truncation",
    "report_sets", "resolve", "resolve_settings", "safe_box", "save_solution", "settings_key",
    "solve", "solve_cached", "step_reach", "target_face", "with_control_grid",
]
