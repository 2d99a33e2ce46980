"""Surface tension and adhesion (Akinci, Akinci & Teschner 2013), calibrated to the physical γ and θ (docs/model.md §14, Eq. 30).

Akinci et al. write the surface force on fluid particle i as a sum over fluid neighbours j of
cohesion (a spline kernel C(r) that attracts beyond r ≈ 0.28 h and repels inside) and a
curvature term built from the surface normals n_i = h Σ_j m_j/ρ_j ∇W_ij, both scaled by the
symmetric correction K_ij = 2ρ0/(ρ_i + ρ_j), and an adhesion to boundary particles b with their
adhesion kernel A(r). Here the adhesion is replaced by the wall acting as liquid of weight
w_i = w(θ_i) (below). Per unit mass (m/s²), with q = r/h, r̂_ij = (x_i − x_j)/r and the
material's physical surface tension γ (N/m) and contact angle θ (rad):

    a_i = − Σ_j k_ij K_ij [ m_j/(ρ0_ij h^d) ĉ(q) r̂_ij + 2 m_j/(m_i + m_j) (n_i − n_j) ]   (cohesion, curvature)
          − k_i K_ib w_i Σ_b [ V_b/h^d ĉ(q_ib) r̂_ib + n_i ]                                  (the wall)

    n_i = h [ Σ_j m_j/ρ_j ∇W_ij + w_i Σ_b V_b ∇W_ib ],   k_ij = γ_ij / (ρ0_ij G) (m/s²),
    γ_ij, ρ0_ij the pair means,  k_i = γ_i/(ρ0_i G),  K_ib = 2ρ0_i/(ρ_i + ρ0_i).

* ĉ(q) = c_s s(q) with Akinci's spline s = (1−q)³q³ for ½ < q ≤ 1, 2(1−q)³q³ − 1/64 for
  0 < q ≤ ½. Written with V_j/h^d
  instead of Akinci's m_j C(r), the weight of cohesion against curvature is one dimensionless
  number c_s at every resolution and density. c_s = 3200/π (:data:`COHESION_SCALE`) is a tenth
  of Akinci's weight for water (ρ0 = 1000 kg/m³, 3D); measured in 2D at d_p = 1 mm, h = 2 d_p:
  with their weight (32000/π) the particles lock into a crystal and a 2:1 block keeps its shape
  (second-moment anisotropy 3.0 → 2.8–3.3 over 0.4 s at μ = 0.05 and 0.5 Pa s); with a tenth it
  rounds up (3.0 → 0.2 in 0.12 s before the calibration factor below; with it, 3.0 → 0.48 and
  hull circularity 0.68 → 0.97 in 0.2 s at μ = 0.05 Pa s, tests/test_surface_tension.py);
  without cohesion the block falls apart. At μ = 0.5 Pa s the block rounds its corners and then
  stays a capsule (anisotropy 2.2 after 0.2 s): the particles still show a yield stress.
* The curvature term carries 2 m_j/(m_i + m_j) (= 1 for equal masses, Akinci's form) and the
  cohesion the pair mean ρ0_ij, so every pair force is equal and opposite: momentum is conserved.
  The normals are SPlisHSPlasH's (∇W_ij as is, pointing into the liquid at its surface).
* **Calibration** G (m²): γ = k ρ0 G. :func:`lattice_constants` computes the flat-surface tension
  of the discrete model on the lattice: the excess anisotropy of the stage's pair virial in a
  periodic lattice slab (Kirkwood–Buff / Irving–Kirkwood, γ = (1/2A) Σ_{i<j} (r_z f_z − r_x f_x)
  over both faces, with the slab's summed densities, normals and K_ij). A relaxed liquid is not
  the lattice: the tension it shows is :data:`RELAXED_TENSION` times the lattice value, measured
  in 2D as the slope of the interior PCISPH pressure against 1/R of resting discs (d_p = 1 mm,
  R = 4.07 and 10.03 d_p, μ = 1 Pa s, 3000 steps of 2e-4 s, the mean pressure inside R/2 over 40
  instants of the last two thirds): with factor 2.43 the slope was 1.27 γ, with 3.38 it was
  0.92 γ; both give 3.1. (Factor 1 gave 2.43 γ at 1 mm and 2.53 γ at 0.5 mm, R = 4, 7, 10 d_p,
  μ = 0.5 Pa s.) With 3.1 the same protocol measures 0.99 γ at d_p = 1 mm and, at d_p = 0.5 mm
  (4200 steps of 7e-5 s), 0.91 γ. :func:`tension_constants` returns the product. In 3D the
  factor is 1.75, measured on resting spheres (**3D calibration** below).
* **Bulk tension**: cohesion has a bulk virial, a uniform tension −p_c = −k ρ0 β_bg (β_bg of
  :func:`lattice_constants`) that the one-sided PCISPH pressure (p ≥ 0, §3.2) carries, so the
  interior PCISPH pressure of a resting drop is p_0 + γ/R with p_0 ≈ p_c, not the Laplace
  pressure alone (2D: p_c = 0.73 γ/h on the lattice, 1.45 γ/R at R = 4 d_p; the fit above gave
  p_0 = 0.55 γ/h). The Laplace pressure is the difference between drops of two radii (p_0
  cancels). An SPH-pressure offset of p_c (zero in the bulk, outward at a free surface) was tried
  with Akinci's full cohesion weight and removed: the relaxed drop is not the lattice, and the
  offset left the interior stretched (ρ ≈ 0.93 ρ0, PCISPH pressure 0).
* **Contact angle** (Young–Dupré, W = γ (1 + cos θ)). A boundary particle b enters as a
  particle of the liquid itself (mass ρ0_i V_b, density ρ0_i, inside the bulk: normal 0) with
  weight w_i: in the cohesion sum, in the normals and in the curvature sum (there as
  n_i − n_b = n_i). At w = 1 a lattice wall is liquid to the liquid (its work of adhesion is
  the work of cohesion 2γ, complete wetting); at w = 0 the wall only holds the liquid by the
  pressure (no wetting). For pure pair forces Young–Dupré would give W = 2γ w (cos θ = 2w − 1).
  The model's W(w) is not that line, and not a line at all: it is measured, and :func:`wetting`
  interpolates the measurement (:data:`WETTING_TABLE`, linear in cos θ). Protocol: 2D,
  d_p = 1 mm, h = 2 d_p, 16 drops of 158 particles, each set down as a 150° cap with every
  particle moved by up to 1 % of a spacing (seeds 0–15), side by side on one two-layer lattice
  plate, γ of water, μ = 0.05 Pa s, free-slip wall, no gravity, Δt = 1 ms, each drop's angle (the
  circular cap with its area and height) averaged over the instants 0.6, 0.7, 0.8 and 0.9 s, and
  the mean of the 16. Measured (w → mean angle, the 16 drops' spread), the drops 60 d_p apart:
  0.200 → 141.9° (±6.7°; the drop hardly leaves its start: at w = 0.1 it leaves the plate),
  0.322 → 118.2°, 0.456 → 105.2°, 0.549 → 91.7° (±7.0°), 0.642 → 81.4°, 0.732 → 65.6°,
  0.817 → 53.5° (±2.5°), 0.894 → 40.2°; 200 d_p apart (at 60 d_p some flatter drops touch
  their neighbours; 33.5° and 28.9° there): 0.960 → 31.5° (±4.7°), 1.013 → 27.3° (±5.5°). At w = 1.053, 1.067 and 1.100
  the drops are still spreading at 0.9 s (20.1° → 17.8°, 19.1° → 16.2°, 14.5° → 11.5° over
  0.6–0.9 s): no static angle to calibrate; the table closes with the limits, complete wetting
  at w = 1.085 (where the earlier straight line below reached W = 2γ; not measured) and no
  adhesion at w = 0 (180°). The spread is ±2–7° (one drop's angle moves that much with its
  start's round-off), the mean's ±0.5–2°. The earlier straight-line fit W/γ = 1.864 w − 0.023
  (9 single drops) was 6.5° and 9.8° too wet at 40° and 50° (the mean of 16 drops at its w for
  50° settled at 40.2°). Checked on 8 other drops (seeds 1000–1007, 100 d_p apart,
  tests/test_surface_tension.py) at 30°, 45°, 60°, 90° and 120°. Why not Akinci's
  adhesion kernel A(r): it acts only on ½ h < r < h, at h = 2 d_p on the first fluid layer
  alone, and pulled a monolayer out over the plate while the body stayed at 100°–120° for a set
  60° and 90° alike. **Not yet right**: the angle is the *advancing* one and the contact line
  has a hysteresis: single drops set down flat (a 20° cap) with the earlier straight-line
  calibration stopped at 16.5°, 17.2° and 64° for a set 30°, 60° and 90° (against its advancing
  40.7°, 55.2°, 107.4° on the same host: 24–46°). 3D uses the 2D table; measured there
  (428-particle caps, the spherical cap's angle from volume and height, docs/model.md §14) it
  holds within 3° from 83° up (set 120° → 122.6°, 90° → 88.7°), but at w ≥ 0.68 (a set 60° and
  below) 3D drops spread completely: 3D angles below about 80° are not calibrated.
* **3D calibration** (RELAXED_TENSION[3] = 1.75): resting spheres of R = 4 and 7 d_p (280 and
  1472 particles; d_p = 1 mm, h = 2 d_p, γ of water, no gravity), started from the lattice with
  every particle displaced by up to d_p/4 (uniform) so that the liquid starts disordered,
  μ = 0.5 Pa s, steps of 0.5 ms (half the viscous bound), PCISPH to a density error of 1e-3
  (at most 30 iterations), the mean PCISPH pressure inside R/2 over 40 instants of the last two
  thirds of the run; the Laplace pressure is the difference of the two drops' interior
  pressures, ratio = difference / 2γ(1/R1 − 1/R2). With factor 1 (the lattice tension) the
  ratio was 1.78, 1.72, 1.73 (each drop in its own scene, three jitter seeds, 1200, 900, 900
  steps) and 1.82 (both drops in one scene, 600 steps, the test's configuration); with factor
  1.78 it was 0.985, 0.996, 0.962 (the three seeds, 900 steps) and 1.014 for cubes of 7³ and 11³
  particles rounding up into spheres (R = 4.34 and 6.82 d_p); with 1.75, in the test's
  configuration, 0.96, 0.98 and 1.04 after 480, 600 and 900 steps. With PCISPH to the default
  1e-2 (the test, twice as fast), 600 steps: 1.835 at factor 1, 0.996 at 1.75. The factor is
  the mean of the thirteen implied factors (1.68–1.84, spread ±5 %). Linear: the interior
  pressures scale with 1/factor (R = 4 d_p: 74.6 → 41.8 Pa from factor 1 to 1.78). The relaxed
  interior is slightly compressed (ρ = 1000.1 kg/m³ at R = 4 d_p, 1000.4–1000.5 at 7 d_p,
  tolerance 1e-3), its pressure positive; the offset p_0 of p = p_0 + 2γ/R is about 6 Pa at
  factor 1.78 (41.8 − 35.9 and 26.8 − 20.6 Pa), not the lattice estimate p_c = γ β_bg/G (32.6 Pa at
  factor 1, 18.6 Pa at 1.75). Drop to drop,
  the frozen disordered structure moves the interior pressure by a few Pa: a third sphere
  (R = 5.5 d_p, 672 particles) lay 3.5 Pa (0.23 × the 4-vs-7 difference of 15 Pa) below the
  line through the other two, so the check needs a pair whose Laplace difference is well above
  that. At d_p = 0.5 mm (the test's scene scaled: μ = 0.35 Pa s for the same Ohnesorge number,
  600 steps of 0.18 ms, half the viscous bound) the ratio was 0.982 (tolerance 1e-3) and
  0.996 (1e-2).
  **Why an earlier check read 3.03, then −0.01**: cubes of 5³ and 8³ particles (R = 3.1 and
  5.0 d_p, μ = 0.2 Pa s, 1500 steps of 0.4 ms), remeasured: ratio 3.04 at factor 1 and −0.03
  at factor 3.03. The 125-particle drop (R = 1.55 h) has no interior (every particle lies within
  h of the surface, its "inside R/2" pressure, 108 Pa at factor 1, is the surface layer's, not
  p_0 + 2γ/R ≈ 80 Pa), which inflated the factor-1 difference; and with the 3× weaker forces it
  was not at rest in the sampling window: its interior was stretched (ρ = 991 kg/m³ at 0.35 s,
  where PCISPH's one-sided clamp p ≥ 0 reads no pressure) and its pressure rose from 10 to 31 Pa
  across the window (mean 18 ± 7.5 Pa), level with the 512-particle drop's 18.7 Pa. The spheres
  above (R ≥ 2 h) relax within the first third of the run and their interiors stay compressed.

Time step: a capillary wave of wavelength d_p must be resolved (Brackbill et al. 1992),
Δt ≤ √(ρ d_p³ / (2π γ)) (``capillary``), and the cohesive tension p_c makes the particle network
stiff: a tension wave of speed c = √(p_c/ρ0) is resolved as the CFL bound resolves the flow,
Δt ≤ 0.4 d_p / c (``cohesion``). Measured: with Akinci's full cohesion weight a 2D block at
d_p = 1 mm blew up at once at 5.9e-4 s (its cohesion bound, 2.3e-4 s, ran); with the weight and
calibration here it runs at 7.4e-4 s and 1.4e-3 s (0.5 and 0.95 × the capillary bound, which is
then the smaller).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..sph.kernels import Kernel
from ..sph.operators import Pairs, gather, gradient_sum
from .base import Stage, StepContext, StepUpdate, largest, limit

COHESION_SCALE = 3200.0 / math.pi  # c_s: ĉ = c_s s(q), a tenth of Akinci's m_j C(r) for water in 3D (module docstring)
RELAXED_TENSION = {2: 3.1, 3: 1.75}  # tension of the relaxed liquid / the lattice value (module docstring)
# The wall's weight w and the mean advancing contact angle (deg) that 16 jittered 2D sessile drops
# settle at with it (module docstring, "Contact angle"); w rises as the angle falls. The two end
# pairs are the physical limits, not measurements: no adhesion (w = 0) at 180°, and complete
# wetting at w = 1.085 (at w ≥ 1.053 the drops still spread at the end of the protocol)
_WETTING_MEASURED = ((0.0, 180.0), (0.2, 141.9), (0.3221, 118.2), (0.4557, 105.2), (0.5488, 91.7), (0.642, 81.4),
                     (0.7323, 65.6), (0.8171, 53.5), (0.8937, 40.2), (0.9598, 31.5), (1.0134, 27.3), (1.085, 0.0))
WETTING_TABLE = {2: _WETTING_MEASURED, 3: _WETTING_MEASURED}  # 3D: the 2D table (holds from 83° up; docstring)


def cohesion_spline(q):
    """ĉ(q) of Akinci et al.'s cohesion kernel (dimensionless; q = r/h): c_s × [(1−q)³q³
    for ½ < q ≤ 1, 2(1−q)³q³ − 1/64 for 0 < q ≤ ½, 0 beyond]."""
    t = jnp.clip(1.0 - q, 0.0, 1.0)
    s = t ** 3 * q ** 3
    s = jnp.where(q <= 0.5, 2.0 * s - 1.0 / 64.0, s)
    return COHESION_SCALE * jnp.where(q < 1.0, s, 0.0)


def _slab_neighbours(dim: int, dp: float, h: float, layers: int, z_of):
    """Lattice images around a column (one particle per layer, periodic horizontally):
    for every layer k, the separations x_k − x_j (m) and the partner layer j of all pairs within h."""
    n = math.ceil(h / dp) + 1
    rng = np.arange(-n, n + 1) * dp
    hor = np.stack(np.meshgrid(*([rng] * (dim - 1)), indexing="ij"), -1).reshape(-1, dim - 1)
    out = []
    for k in range(layers):
        seps, partners = [], []
        for j in range(layers):
            dz = z_of(k) - z_of(j)
            r = np.concatenate([-hor, np.full((len(hor), 1), dz)], 1)
            d = np.linalg.norm(r, axis=1)
            keep = (d < h) & (d > 0)
            seps.append(r[keep])
            partners.append(np.full(int(keep.sum()), j))
        out.append((np.concatenate(seps), np.concatenate(partners)))
    return out


@functools.lru_cache(maxsize=64)
def lattice_constants(kernel: Kernel, spacing: float) -> tuple[float, float]:
    """``(G, β_bg)`` (m², m) of the model on the cubic lattice of ``spacing`` (m) with ``kernel``.

    G is the flat-surface tension per unit k ρ0 (γ = k ρ0 G) from the pair-virial anisotropy of a
    periodic slab of 24 lattice layers; β_bg the bulk cohesive tension per unit k ρ0
    (p_c = k ρ0 β_bg = −(1/2d V) Σ_j r_j·f_j over a full lattice neighbourhood). Host side (NumPy).
    """
    dim, h = kernel.dim, kernel.h
    from ..sph.kernels import lattice_offsets, lattice_volume

    vol = lattice_volume(Kernel(kernel.name, dim, h), spacing)
    area = spacing ** (dim - 1)

    def ev(f, *a):
        with jax.ensure_compile_time_eval():
            return np.asarray(f(*[jnp.asarray(v) for v in a]), np.float64)

    # bulk virial of cohesion (k = ρ0 = 1, m = V): f·r = −V²/h^d ĉ(q) r
    off = lattice_offsets(dim, spacing, h)
    rb = np.linalg.norm(off, axis=1)
    beta_bg = vol / (2 * dim * h ** dim) * float(np.sum(ev(cohesion_spline, rb / h) * rb))

    # periodic slab: densities, normals (vertical), then the pair virial of the stage's forces
    layers = 24
    z = lambda k: (k + 0.5) * spacing
    nb = _slab_neighbours(dim, spacing, h, layers, z)
    rho = np.array([vol * (kernel.w0() + np.sum(ev(kernel.w, np.sum(r * r, 1)))) for r, _ in nb])  # ρ/ρ0
    grads = [ev(kernel.grad_w, r) for r, _ in nb]
    normal = np.array([h * np.sum((vol / rho[j])[:, None] * g, 0) for (r, j), g in zip(nb, grads)])
    total = 0.0
    for k, (r, j) in enumerate(nb):
        d = np.linalg.norm(r, axis=1)
        K = 2.0 / (rho[k] + rho[j])
        f = -K[:, None] * (vol * vol / h ** dim * ev(cohesion_spline, d / h)[:, None] * r / d[:, None]
                           + vol * (normal[k] - normal[j]))
        total += 0.5 * float(np.sum(r[:, -1] * f[:, -1] - r[:, 0] * f[:, 0]))
    G = total / (2.0 * area)

    return float(G), float(beta_bg)


def tension_constants(kernel: Kernel, spacing: float) -> tuple[float, float]:
    """``(G, β_bg)`` of :func:`lattice_constants` with G times :data:`RELAXED_TENSION`:
    the calibration the stage uses (γ = k ρ0 G)."""
    G, beta_bg = lattice_constants(kernel, spacing)
    return G * RELAXED_TENSION[kernel.dim], beta_bg


def wetting(contact_angle, dim: int):
    """The wall's weight w(θ) as liquid (dimensionless; docs/model.md Eq. 30a): the weight at which
    sessile drops settle at the advancing contact angle θ (rad), interpolated linearly in cos θ
    between the pairs of :data:`WETTING_TABLE` (measured from 27.3° to 141.9°; 0° at w = 1.085 and
    180° at w = 0 are the limits of complete and of no wetting)."""
    w, angle = (np.asarray(c, np.float64) for c in zip(*WETTING_TABLE[dim]))
    cos = jnp.cos(contact_angle)
    return jnp.interp(cos, np.cos(np.radians(angle)).astype(cos.dtype), w.astype(cos.dtype))


def surface_accel(kernel: Kernel, ff: Pairs, fb: Pairs, mass: Float[Array, " n"], rho: Float[Array, " n"],
                  rest_density: Float[Array, " n"], gamma: Float[Array, " n"], contact_angle: Float[Array, " n"],
                  boundary_volume: Float[Array, " m"], spacing: float) -> Float[Array, "n dim"]:
    """The module docstring's a_i (m/s², Eq. 30 of docs/model.md §14): cohesion and curvature
    over the fluid pairs ``ff``, the wall as liquid of weight w(θ_i) over the boundary pairs
    ``fb``; ``mass`` are effective masses (kg), ``rho`` summed densities and ``rest_density``
    ρ0 (kg/m³), ``gamma`` γ (N/m) and ``contact_angle`` θ (rad) per particle,
    ``boundary_volume`` V_b (m³)."""
    G, _ = tension_constants(kernel, spacing)
    h, dim = kernel.h, kernel.dim
    w_i = wetting(contact_angle, dim)
    j = ff.j
    m_j, rho_j = gather(mass, j), gather(rho, j)
    rho0_j = gather(rest_density, j)
    rho0_ij = jnp.where(ff.mask > 0, 0.5 * (rest_density[:, None] + rho0_j), 1.0)
    k_ij = 0.5 * (gamma[:, None] + gather(gamma, j)) / (rho0_ij * G) * ff.mask
    K_ij = 2.0 * rho0_ij / (rho[:, None] + jnp.where(ff.mask > 0, rho_j, rho[:, None]))
    normal = h * (gradient_sum(ff, mass / rho) + w_i[:, None] * fb.spread(gradient_sum(fb, boundary_volume)))
    rhat = ff.rij / ff.r[..., None]
    cohesion = (m_j / (rho0_ij * h ** dim) * cohesion_spline(ff.r / h))[..., None] * rhat
    m_sum = mass[:, None] + m_j
    share = jnp.where(m_sum > 0, 2.0 * m_j / jnp.where(m_sum > 0, m_sum, 1.0), 0.0)
    curvature = share[..., None] * (normal[:, None, :] - gather(normal, j))
    a = -jnp.einsum("nk,nkd->nd", k_ij * K_ij, cohesion + curvature)
    # the wall as bulk liquid of weight w_i (mass ρ0_i V_b, density ρ0_i, normal 0)
    k_i = gamma / (rest_density * G)
    K_ib = 2.0 * rest_density / (rho + rest_density)
    rhat_b = fb.rij / fb.r[..., None]
    coh_b = gather(boundary_volume, fb.j) / h ** dim * cohesion_spline(fb.r / h) * fb.mask
    wall = fb.spread(jnp.einsum("nk,nkd->nd", coh_b, rhat_b) + jnp.sum(fb.mask, 1)[:, None] * fb.own(normal))
    return a - (k_i * K_ib * w_i)[:, None] * wall


class SurfaceTension(Stage):
    """Cohesion, curvature and adhesion of Akinci et al. (2013) at the materials' γ and θ
    (:func:`surface_accel`), added to the non-pressure acceleration. Compiled where
    ``Features.surface_tension`` is on (opt-in: :func:`jaxpaint.scenes.paint.features_for`'s
    ``surface_forces``)."""

    phase = "force"
    name = "surface_tension"
    feature = "surface_tension"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        a = surface_accel(ctx.kernel, ctx.ff, ctx.fb, ctx.mass, ctx.rho, ctx.rest_density,
                          ctx.per_particle("surface_tension"), ctx.per_particle("contact_angle"),
                          ctx.boundary.volume, ctx.cfg.spacing)
        return eqx.tree_at(lambda u: u.accel, update, update.accel + a)

    def dt_bounds(self, cfg, params) -> dict[str, float]:
        """Capillary bound √(ρ d_p³ / (2π γ)) (Brackbill et al. 1992) and cohesion bound
        0.4 d_p / √(p_c/ρ0) at the largest γ and the lightest rest density."""
        rho0 = float(jnp.min(params.rest_density))
        g = largest(params.surface_tension)
        G, beta_bg = tension_constants(cfg.kern, cfg.spacing)
        wave = math.sqrt(g * beta_bg / (rho0 * G))  # √(p_c/ρ0), m/s
        return {"capillary": limit(math.sqrt(rho0 * cfg.spacing ** 3 / (2 * math.pi)), math.sqrt(g) if g > 0 else 0.0),
                "cohesion": limit(0.4 * cfg.spacing, wave)}
