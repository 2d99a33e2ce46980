"""DFSPH pressure (Bender & Koschier 2015, 2017; docs/model.md §3.2): a divergence-free solve and a
constant-density solve on the step's kernel gradients, warm-started from the previous step.

Both solves find pressures p ≥ 0 (Pa) whose acceleration is Eq. (3) of docs/model.md, the
symmetric form with rest densities in the denominators that PCISPH uses,

    a_i(p) = −(p_i/ρ0_i²) S_i − Σ_j m_j (p_j/ρ0_j²) ∇W_ij   (m/s²),
    S_i = Σ_j m_j ∇W_ij + ρ0_i Σ_b V_b ∇W_ib               (kg/m⁴),

with the Akinci boundary mass ρ0_i V_b and effective masses m_j = (1 − a_j) m_j^full. The pair
term is antisymmetric, so Σ_i m_i a_i = 0 over the fluid: momentum is conserved.

**Density change from a velocity field** (no kernel is re-evaluated inside the solves: the
step's pairs ∇W_ij, the sums S_i and m_j ∇W_ij are fixed for the step; walls are static):

    (Dρ/Dt)_i(v) = Σ_j m_j (v_i − v_j)·∇W_ij + ρ0_i Σ_b V_b v_i·∇W_ib
                 = v_i·S_i − Σ_j m_j v_j·∇W_ij                (kg/m³/s).

**DFSPH factor** (once per step): the diagonal of the map p ↦ Δt (Dρ/Dt)(Δt a(p)) is
−(Δt²/ρ0_i²) D_i with D_i = |S_i|² + m_i Σ_j m_j |∇W_ij|² (kg²/m⁸), so

    α_i = ρ0_i² / D_i   (m²; 0 where D_i vanishes: a particle with no neighbours).

**Relaxed Jacobi with a clamped total pressure** (each solve): the error is linear in p,
e_i(p) = s_i + (1 − a_i) Δt² (Dρ/Dt)_i(a(p)) (kg/m³) with a source s_i fixed for the solve, and
p_i ← max(p_i + ω α_i e_i / Δt², 0), ω = ``cfg.dfsph_relaxation`` (0.5 by default, as in
SPlisHSPlasH; measured on the settled tank, the eigenvalues of diag⁻¹ A lie in (0, 2.2], so
ω = 0.5 converges and ω = 1 need not). Clamping the total rather than the increment lets an
over-corrected (or over-warm-started) region release pressure. Particles that are fully
absorbed build no pressure (the weight 1 − a_i, as in PCISPH).

1. *Divergence-free solve* on the velocity at the start of the step v^n, with the source
   s_i = (1 − a_i) max(Δt (Dρ/Dt)_i(v^n), 0) (only compression is removed), and s_i = 0 where a
   particle has fewer than 7 (2D) / 20 (3D) fluid and wall neighbours within h (the free
   surface, where the density rate is not meaningful); stopped when the mean of
   max(e_i, 0)/ρ0_i is ≤ ``cfg.dfsph_divergence_tol``.
2. *Constant-density solve* on the predicted velocity v* = v^n + Δt a(p^v) + Δt a^np, with
   s_i = (1 − a_i) (ρ_i + Δt (Dρ/Dt)_i(v*) − ρ0_i), ρ_i the step's summed density of §2 (which
   keeps a soaking particle's own term at its full mass), so that e_i is the weighted error of
   ρ*_i = ρ_i + Δt (Dρ/Dt)_i(v* + Δt a(p^ρ)); stopped when the mean of max(e_i, 0)/ρ0_i is
   ≤ ``cfg.pci_tol`` (PCISPH compares the largest).

With one set of pairs per step, the divergence-free solve of DFSPH (which follows the position
update and the neighbour search) is the first solve of the next step, on the velocity the
density solve produced; it is therefore run first here, on v^n.

The step's pressure acceleration is a(p^v + p^ρ) (the integration sets
v^{n+1} = v^n + Δt (a^np + a^p)), and ``Fluid.pressure`` = p^v + p^ρ (Pa), the pressure of that
acceleration (absorption's p_h). Warm start: each solve starts from half the previous step's
pressure (``Fluid.kappa_divergence``, ``Fluid.kappa_density``) where its source is positive, and
from 0 elsewhere (as SPlisHSPlasH does); a state built with ``pressure_solver="dfsph"`` has these
fields, one built for PCISPH starts every step from zero.

**Mirrored wall pressure** (``cfg.wall_pressure == "mirror"``, opt-in; docs/model.md §3.3; Adami,
Hu & Adams 2012, pairwise). The boundary term of Eq. (3) above counts the wall once, so at the
exact hydrostatic pressure a wall-adjacent particle is pushed into the wall (−100 m/s² on the
2D tank's floor row). With the mirror the wall pair term carries a wall pressure p_b extrapolated
hydrostatically from p_i (g the gravity vector, m/s²):

    a_i(p) = −Σ_j m_j (p_i/ρ0_i² + p_j/ρ0_j²) ∇W_ij − Σ_b ρ0_i V_b (p_i + p_b)/ρ0_i² ∇W_ib,
    p_b = max(p_i + c_ib, 0),   c_ib = ρ0_i g·(x_b − x_i)   (Pa),

i.e. the single-term a_i(p) plus −(1/ρ0_i) Σ_b V_b p_b ∇W_ib. This a(p) is piecewise affine
(a(0) ≠ 0 below a fluid particle: the hydrostatic part), so the divergence-free solve uses
a(p) − a(0) and the constant-density solve a(p^v + p) − a(p^v) + a(0) (with a(0) belonging to
the density solve, which sees gravity); their sum is a(p^v + p^ρ), the step's acceleration.
The density and its rate keep the Akinci wall counted once (S_i above). The factor follows:
where p_b > 0, ∂a_i/∂p_i = −S'_i/ρ0_i² with S'_i = S_i + ρ0_i Σ_b χ_ib V_b ∇W_ib,
χ_ib = [p̃_i + c_ib > 0] (the wall part doubled), so the diagonal of the density map is
−(Δt²/ρ0_i²) D'_i and

    α_i = ρ0_i² / D'_i,   D'_i = S_i·S'_i + m_i Σ_j m_j |∇W_ij|²   (kg²/m⁸),

χ taken at p̃ = the last step's pressure ``Fluid.pressure`` (fixed for the step; 0 where D'_i is
not positive). Per Jacobi update this adds one pass over the fluid–wall pairs (no gather).

Options of both solves (defaults as above): ``cfg.dfsph_warm_start`` is the share of the last
step's pressure a solve starts from (0.5), ``cfg.dfsph_warm_everywhere`` starts it at every
particle rather than only where the source compresses, and ``cfg.dfsph_compression_only`` clamps
the constant-density source to s_i ≥ 0 (only compression is corrected, as in the divergence
solve and SPlisHSPlasH). ``cfg.wall_pressure == "adami"`` interpolates each wall particle's
pressure from all its fluid neighbours (docs/model.md Eq. 3b, :class:`WallMirror`), and
``cfg.dfsph_error_filter`` Shepard-averages the constant-density error at the warm start where
the neighbourhood is filled (Eq. 3c, :func:`shepard_average`); the `hydrostatic` preset's
resting tank uses both (``scenes.engine.RESTING_TANK``).

Stops: at least ``cfg.pci_min_iterations`` (the divergence-free solve:
``cfg.dfsph_divergence_min_iterations`` where set) and at most ``cfg.pci_iterations`` Jacobi updates per
solve (``lax.while_loop``); with ``cfg.pci_fixed`` exactly ``cfg.pci_iterations`` per solve
(``lax.fori_loop``, reverse-mode differentiable). Each update costs two passes over the
fluid–fluid pairs (a gather of p/ρ0² and one of v, no kernel evaluation, no boundary pass).
The step reports the density solve's final mean error as ``pressure_residual`` and the updates
of both solves together as ``pressure_iterations``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..sph.operators import Pairs, component_sum, dot_sum, gather, gather_components, gradient_sum
from .base import Stage, StepContext, StepUpdate

WARM_START = 0.5  # default share of the last step's pressure a solve starts from (cfg.dfsph_warm_start)
FILLED_NEIGHBOURS = {2: 7, 3: 20}  # fewer neighbours (fluid + wall): no divergence source


class DFSPHResult(eqx.Module):
    """DFSPH outcome: the two pressures (Pa), the pressure acceleration a(p^v + p^ρ) (m/s²), the
    final mean relative errors of the density and divergence solves and their Jacobi updates."""
    density_pressure: Float[Array, " n"]
    divergence_pressure: Float[Array, " n"]
    accel: Float[Array, "n dim"]
    residual: Float[Array, ""]
    divergence_residual: Float[Array, ""]
    iterations: Int[Array, ""]
    divergence_iterations: Int[Array, ""]


def dfsph_factor(ff: Pairs, self_sum: Float[Array, "n dim"], mass_eff: Float[Array, " n"],
                 rest_density: Float[Array, " n"], mirror_sum: Float[Array, "n dim"] | None = None
                 ) -> Float[Array, " n"]:
    """α_i = ρ0_i² / (S_i·S'_i + m_i Σ_j m_j |∇W_ij|²) (m²), 0 where the denominator is not
    positive (a particle without neighbours). S'_i = S_i + ``mirror_sum`` (the mirrored wall's
    ρ0_i Σ_b χ_ib V_b ∇W_ib, kg/m⁴, module docstring); without it S'_i = S_i."""
    grad_sq = sum(g * g for g in ff.grad_c)
    other = self_sum if mirror_sum is None else self_sum + mirror_sum
    denom = jnp.sum(self_sum * other, -1) + mass_eff * jnp.sum(gather(mass_eff, ff.j) * grad_sq, 1)
    ok = denom > 1e-12 * jnp.max(denom, initial=0.0)
    return jnp.where(ok, rest_density ** 2 / jnp.where(ok, denom, 1.0), 0.0)


def _jacobi(apply, response, source, p0, alpha, rest_density, dt, relaxation, tol, iterations, min_iterations,
            fixed, start=None):
    """Relaxed Jacobi p ← max(p + ω α e(p)/Δt², 0) from ``p0``, with the error
    e(p) = source + response(a(p)) (kg/m³), ``apply(p)`` = a(p); ``start`` = (a(p0), e(p0)) where
    the caller has them already. Returns p, a(p), the mean of max(e, 0)/ρ0 at the returned p, and
    the updates made."""
    gain = relaxation * alpha / (dt * dt)

    def residual(e):
        return jnp.mean(jnp.maximum(e, 0.0) / rest_density)

    def evaluate(p):
        a = apply(p)
        e = source + response(a)
        return a, e, residual(e)

    def body(carry):
        p, _, e, _, it = carry
        p = jnp.maximum(p + gain * e, 0.0)
        a, e, res = evaluate(p)
        return p, a, e, res, it + 1

    if start is None:
        a0, e0, r0 = evaluate(p0)
    else:
        a0, e0 = start
        r0 = residual(e0)
    init = (p0, a0, e0, r0, jnp.zeros((), jnp.int32))
    if fixed:
        out = jax.lax.fori_loop(0, iterations, lambda _, c: body(c), init)
    else:
        def cond(c):
            it, res = c[4], c[3]
            return (it < iterations) & ((it < min_iterations) | (res > tol))

        out = jax.lax.while_loop(cond, body, init)
    p, a, _, res, it = out
    return p, a, res, it


def filled_neighbourhood(ff: Pairs, fb: Pairs, dim: int) -> Bool[Array, " n"]:
    """Whether a particle's neighbourhood is filled (at least :data:`FILLED_NEIGHBOURS` fluid and
    wall neighbours; else it is at the free surface and its density rate is no divergence
    source). Counted are the neighbours strictly inside the support, a kernel value above 1e-6
    of the particle's largest: a lattice neighbour at exactly r = h (W = 0) is listed or not by
    float32 round-off, and counting it made the switch differ between identical particles (80 of
    the 160 on the 3D tank's top row, whose counts were 18–23 about the threshold of 20)."""
    w_f, w_b = ff.w * ff.mask, fb.w * fb.mask
    largest = jnp.maximum(jnp.max(w_f, axis=1, initial=0.0), fb.spread(jnp.max(w_b, axis=1, initial=0.0)))
    inside = jnp.sum(w_f > 1e-6 * largest[:, None], 1) + \
        fb.spread(jnp.sum(w_b > 1e-6 * fb.own(largest)[:, None], 1))
    return inside >= FILLED_NEIGHBOURS[dim]


def _wall_sum(values: Float[Array, "n kb"], wall: Int[Array, "n kb"], n_wall: int) -> Float[Array, " m"]:
    """Σ over the fluid neighbours i of each wall particle b of ``values``_ib (a scatter over the
    fluid–wall pairs; the padding index n_wall collects the unlisted pairs and is dropped)."""
    return jnp.zeros((n_wall + 1,), values.dtype).at[jnp.minimum(wall, n_wall)].add(values)[:-1]


class WallMirror(eqx.Module):
    """The mirrored wall of the module docstring over one step's fluid–wall pairs: the
    hydrostatic offsets c_ib = ρ0_i g·(x_b − x_i) (Pa; 0 on unlisted pairs) and the terms
    V_b ∇W_ib / ρ0_i (m²/kg, so that Pa times it is m/s²). With ``share`` (s_ib = W_ib / Σ_i' W_i'b
    on the listed pairs, fixed for the step), ``wall`` (the pairs' wall indices) and ``n_wall`` it
    is the Adami wall (``wall_pressure="adami"``): each wall particle's pressure is interpolated
    from all its fluid neighbours (Eq. 3b) instead of mirrored from the one fluid particle of the
    pair. ``pairs`` are the step's fluid–wall pairs (for their rows: :meth:`Pairs.own`,
    :meth:`Pairs.spread`)."""
    pairs: Pairs
    offset: Float[Array, "r kb"]
    vol_grad: tuple[Float[Array, "r kb"], ...]  # by component
    share: Float[Array, "r kb"] | None = None
    wall: Int[Array, "r kb"] | None = None
    n_wall: int = eqx.field(static=True, default=0)

    def _unclamped(self, p: Float[Array, " n"]) -> Float[Array, "r kb"]:
        """p_b before the clamp at 0, on every listed pair (Pa): p_i + c_ib mirrored, or the
        Adami wall's Σ_i s_ib (p_i + c_ib) of Eq. 3b."""
        p_i = self.pairs.own(p)[:, None]
        if self.share is None:
            return p_i + self.offset
        return gather(_wall_sum(self.share * (p_i + self.offset), self.wall, self.n_wall), self.wall)

    def pair_pressure(self, p: Float[Array, " n"]) -> Float[Array, "r kb"]:
        """p_b = max(unclamped, 0) on every listed pair (Pa)."""
        return jnp.maximum(self._unclamped(p), 0.0)

    def accel(self, p: Float[Array, " n"]) -> Float[Array, "n dim"]:
        """The mirror's addition to the single-term a_i(p): −(1/ρ0_i) Σ_b V_b p_b ∇W_ib (m/s²)."""
        return -self.pairs.spread(component_sum(self.pair_pressure(p), self.vol_grad))

    def doubled_sum(self, p: Float[Array, " n"], rest_density: Float[Array, " n"]) -> Float[Array, "n dim"]:
        """ρ0_i Σ_b χ_ib s_ib V_b ∇W_ib (kg/m⁴) with χ_ib = [p_b > 0 before its clamp]: the wall part
        of S'_i; s_ib = ∂p_b/∂p_i, 1 for the mirror and W_ib / Σ_i' W_i'b for the Adami wall."""
        chi = (self._unclamped(p) > 0.0).astype(p.dtype)
        if self.share is not None:
            chi = chi * self.share
        return (rest_density ** 2)[:, None] * self.pairs.spread(component_sum(chi, self.vol_grad))  # vol_grad has 1/ρ0


def wall_mirror(fb: Pairs, rest_density: Float[Array, " n"], boundary_volume: Float[Array, " m"],
                gravity: Float[Array, " dim"], interpolated: bool = False) -> WallMirror:
    """:class:`WallMirror` of the pairs ``fb`` (``fb.rij`` = x_i − x_b, so c_ib = −ρ0_i g·r_ib);
    ``interpolated``: the Adami wall (each wall pressure from all its fluid neighbours, Eq. 3b)."""
    rho0 = fb.own(rest_density)[:, None]
    offset = -rho0 * sum(r * gravity[d] for d, r in enumerate(fb.rij_c)) * fb.mask
    volume = gather(boundary_volume, fb.j) / jnp.where(rho0 > 0, rho0, 1.0)  # (padding rows have ρ0 = 0)
    vol_grad = tuple(volume * g for g in fb.grad_c)
    if interpolated:
        n_wall = boundary_volume.shape[0]
        weight = fb.w * fb.mask
        den = gather(_wall_sum(weight, fb.j, n_wall), fb.j)
        return WallMirror(pairs=fb, offset=offset, vol_grad=vol_grad, share=weight / jnp.where(den > 0, den, 1.0),
                          wall=fb.j, n_wall=n_wall)
    return WallMirror(pairs=fb, offset=offset, vol_grad=vol_grad)


def shepard_average(ff: Pairs, field: Float[Array, " n"], volume: Float[Array, " n"],
                    own_weight: Float[Array, ""]) -> Float[Array, " n"]:
    """The Shepard average of a per-particle field over the fluid neighbours, the particle's own
    term included (docs/model.md Eq. 3c): (V_i W(0) f_i + Σ_j V_j W_ij f_j) / (V_i W(0) + Σ_j V_j W_ij),
    ``volume`` V_j (m³; 0 leaves a particle out of its neighbours' averages), ``own_weight``
    W(0) (1/m^dim). Exact for a constant field; a field alternating between neighbours (the
    lattice checkerboard) is averaged away."""
    vj = gather(volume, ff.j)
    own = own_weight * volume
    num = own * field + jnp.sum(ff.w * vj * gather(field, ff.j), 1)
    den = own + jnp.sum(ff.w * vj, 1)
    return num / jnp.where(den > 0, den, 1.0)


def pressure_acceleration(ff: Pairs, fb: Pairs, p: Float[Array, " n"], mass_eff: Float[Array, " n"],
                          rest_density: Float[Array, " n"], boundary_volume: Float[Array, " m"],
                          gravity: Float[Array, " dim"] | None = None, interpolated: bool = False
                          ) -> Float[Array, "n dim"]:
    """a_i(p) of the module docstring (m/s²) for a pressure field ``p`` (Pa): Eq. (3) with the
    wall counted once, or with the mirrored wall pressure when ``gravity`` (m/s²) is given
    (``interpolated``: the Adami wall of Eq. 3b)."""
    inv_rho0_sq = 1.0 / (rest_density * rest_density)
    self_sum = gradient_sum(ff, mass_eff) + rest_density[:, None] * fb.spread(gradient_sum(fb, boundary_volume))
    q = p * inv_rho0_sq
    a = -q[:, None] * self_sum - gradient_sum(ff, q * mass_eff)
    if gravity is not None:
        a = a + wall_mirror(fb, rest_density, boundary_volume, gravity, interpolated).accel(p)
    return a


def dfsph(dt, ff: Pairs, fb: Pairs, v: Float[Array, "n dim"], a_np: Float[Array, "n dim"],
          rho: Float[Array, " n"], mass_eff: Float[Array, " n"], rest_density: Float[Array, " n"],
          weight: Float[Array, " n"], boundary_volume: Float[Array, " m"], *, iterations: int, min_iterations: int,
          tol: float, divergence_tol: float, fixed: bool, relaxation: float = 0.5,
          kappa_density: Float[Array, " n"] | None = None,
          kappa_divergence: Float[Array, " n"] | None = None,
          gravity: Float[Array, " dim"] | None = None, pressure_ref: Float[Array, " n"] | None = None,
          warm_start: float = WARM_START, warm_everywhere: bool = False,
          compression_only: bool = False, interpolated_wall: bool = False,
          error_filter_weight: Float[Array, ""] | None = None,
          divergence_min_iterations: int | None = None) -> DFSPHResult:
    """The divergence-free then the constant-density solve of the module docstring over the
    step's pairs ``ff``/``fb``. ``v`` is the velocity at the start of the step, ``a_np`` the
    non-pressure acceleration, ``rho`` the summed density (§2), ``weight`` = 1 − a_i; the
    ``kappa_*`` (Pa) are the warm starts (zero when ``None``). With ``gravity`` (m/s²) the wall
    pressure is mirrored (``wall_pressure="mirror"``), its factor's χ taken at ``pressure_ref``
    (Pa; the last step's pressure, zero when ``None``). ``warm_start``, ``warm_everywhere`` and
    ``compression_only`` are the options of the module docstring; ``interpolated_wall`` makes the
    mirror the Adami wall (Eq. 3b); with ``error_filter_weight`` (W(0), 1/m^dim) the
    constant-density error at the warm start is Shepard-averaged where the neighbourhood is
    filled (Eq. 3c). ``divergence_min_iterations`` (default ``min_iterations``) is the divergence-free
    solve's own least number of Jacobi updates."""
    n, dim = v.shape
    inv_rho0_sq = 1.0 / (rest_density * rest_density)
    # S_i = Σ_j m_j ∇W_ij + ρ0_i Σ_b V_b ∇W_ib and the pair terms m_j ∇W_ij, fixed for the step
    self_sum = gradient_sum(ff, mass_eff) + rest_density[:, None] * fb.spread(gradient_sum(fb, boundary_volume))
    mass_j = gather(mass_eff, ff.j)
    mass_grad = tuple(mass_j * g for g in ff.grad_c)  # m_j ∇W_ij by component
    mirror = None if gravity is None else wall_mirror(fb, rest_density, boundary_volume, gravity, interpolated_wall)
    if mirror is None:
        alpha = dfsph_factor(ff, self_sum, mass_eff, rest_density)
    else:
        p_ref = jnp.zeros((n,), v.dtype) if pressure_ref is None else pressure_ref
        alpha = dfsph_factor(ff, self_sum, mass_eff, rest_density, mirror.doubled_sum(p_ref, rest_density))

    def accel(p):
        q = p * inv_rho0_sq
        a = -q[:, None] * self_sum - component_sum(gather(q, ff.j), mass_grad)
        return a if mirror is None else a + mirror.accel(p)

    def rate(u):  # (Dρ/Dt)_i = u_i·S_i − Σ_j m_j u_j·∇W_ij (kg/m³/s)
        return jnp.sum(u * self_sum, -1) - dot_sum(gather_components(u, ff.j), mass_grad)

    def response(a):  # density change over Δt from the velocity change Δt a
        return weight * (dt * dt) * rate(a)

    def warm(kappa, source):  # a share of the last step's pressure, where the source compresses
        if kappa is None:
            return jnp.zeros((n,), v.dtype)
        return warm_start * kappa if warm_everywhere else jnp.where(source > 0, warm_start * kappa, 0.0)

    common = {"rest_density": rest_density, "dt": dt, "relaxation": relaxation, "iterations": iterations,
              "fixed": fixed}
    divergence_min = min_iterations if divergence_min_iterations is None else divergence_min_iterations
    # divergence-free solve: only compression is a source, and not at a particle with a
    # deficient neighbourhood (the free surface), whose density rate is not meaningful
    filled = filled_neighbourhood(ff, fb, dim)
    src_v = weight * jnp.where(filled, jnp.maximum(dt * rate(v), 0.0), 0.0)
    if mirror is None:
        accel_v = accel
    else:  # the mirror's hydrostatic part a(0) belongs to the density solve
        a_zero = accel(jnp.zeros((n,), v.dtype))

        def accel_v(p):
            return accel(p) - a_zero
    p_v, a_v, res_v, it_v = _jacobi(accel_v, response, src_v, warm(kappa_divergence, src_v), alpha,
                                    tol=divergence_tol, min_iterations=divergence_min, **common)
    # constant-density solve on v* = v + Δt (a^v + a^np)
    v_star = v + dt * (a_v + a_np)
    src_r = weight * (rho - rest_density + dt * rate(v_star))
    if compression_only:
        src_r = jnp.maximum(src_r, 0.0)
    if mirror is None:
        accel_r = accel
    else:  # a(p^v + p) − a^v, so that a^v + a^ρ = a(p^v + p^ρ)
        def accel_r(p):
            return accel(p_v + p) - a_v
    p_warm = warm(kappa_density, src_r)
    start = None
    if error_filter_weight is not None:  # Eq. 3c: the error at the warm start, Shepard-averaged where filled
        a_warm = accel_r(p_warm)
        start_response = response(a_warm)
        error = src_r + start_response
        error = jnp.where(filled, shepard_average(ff, error, mass_eff / rest_density, error_filter_weight), error)
        src_r = error - start_response
        start = (a_warm, error)  # e(p_warm) = src_r + response(a_warm): the Jacobi loop need not evaluate it again
    p_r, a_r, res_r, it_r = _jacobi(accel_r, response, src_r, p_warm, alpha, tol=tol, start=start,
                                    min_iterations=min_iterations, **common)
    return DFSPHResult(density_pressure=p_r, divergence_pressure=p_v, accel=a_v + a_r, residual=res_r,
                       divergence_residual=res_v, iterations=it_r, divergence_iterations=it_v)


class DFSPH(Stage):
    """The pressure solve of the module docstring on the non-pressure acceleration of the stages
    before it (``SimConfig.pressure_solver == "dfsph"``)."""

    phase = "pressure"
    name = "dfsph"

    @classmethod
    def needed(cls, cfg) -> bool:
        return cfg.pressure_solver == "dfsph"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        cfg, f = ctx.cfg, ctx.fluid
        res = dfsph(ctx.dt, ctx.ff, ctx.fb, f.v, update.accel, ctx.rho, ctx.mass, ctx.rest_density, ctx.weight,
                    ctx.boundary.volume, iterations=cfg.pci_iterations, min_iterations=cfg.pci_min_iterations,
                    tol=cfg.pci_tol, divergence_tol=cfg.dfsph_divergence_tol, fixed=cfg.pci_fixed,
                    relaxation=cfg.dfsph_relaxation, kappa_density=f.kappa_density,
                    kappa_divergence=f.kappa_divergence,
                    gravity=jnp.asarray(cfg.gravity, f.v.dtype) if cfg.wall_pressure != "single" else None,
                    pressure_ref=f.pressure, warm_start=cfg.dfsph_warm_start,
                    warm_everywhere=cfg.dfsph_warm_everywhere, compression_only=cfg.dfsph_compression_only,
                    interpolated_wall=cfg.wall_pressure == "adami",
                    error_filter_weight=ctx.kernel.w0() if cfg.dfsph_error_filter else None,
                    divergence_min_iterations=cfg.dfsph_divergence_min_iterations)
        fluid = eqx.tree_at(lambda q: q.pressure, update.fluid, res.density_pressure + res.divergence_pressure)
        if f.kappa_density is not None and f.kappa_divergence is not None:
            fluid = eqx.tree_at(lambda q: (q.kappa_density, q.kappa_divergence), fluid,
                                (res.density_pressure, res.divergence_pressure), is_leaf=lambda x: x is None)
        return eqx.tree_at(lambda u: (u.pressure_accel, u.fluid, u.pressure_residual, u.pressure_iterations), update,
                           (res.accel, fluid, res.residual, res.iterations + res.divergence_iterations))
