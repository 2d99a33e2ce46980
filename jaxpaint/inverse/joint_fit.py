"""Joint film fits over several scans of one paint, and the prediction of scans not fitted
(issue 15, items 5 and 6; docs/model.md §12.3, "Joint fits and held-out strokes").

One image rarely determines a paint: a stroke's footprint, load and paper fix most of what it
looks like, and the few paint parameters the film phase (Eqs. 36–42) adds are correlated in one
image. Several strokes of the same paint, each from its own footprint (Eqs. 42d–e) on its own
grid, share the paint: :class:`JointFilmProblem` fits one :class:`~jaxpaint.inverse.fit.ParamSpace`
of ``paint.NAME`` parameters to all of them at once. Its residual vector is the concatenation of
the members' (Eq. 43 below), so Levenberg–Marquardt, the Laplace std and the verdicts of
:mod:`jaxpaint.inverse.identifiability` work on it unchanged:

    r(u) = [r_1(u); r_2(u); …; r_n(u)],   L(u) = |r|² = Σ_i L_i(u)            (43)

with r_i, L_i the residuals and image loss of member i (:func:`jaxpaint.inverse.losses.residuals`,
dimensionless after the loss's own scaling). The compared "image" of the joint problem is the
concatenation of the members' flattened compared images (kg/m², or target-scaled for photos),
so the Laplace std's pixel residual S − T and the verdicts' image norms run over all scans.

A fit means something when it predicts what it was not fitted to: :func:`held_out_losses`
carries each held-out scan's own footprint wet to dry with (a) the fitted paint and (b) the
start ("default") paint and reports its image loss against its scan, the same loss
(:meth:`FilmFitProblem.loss <jaxpaint.inverse.film_fit.FilmFitProblem.loss>`) the fit minimises.
For scale, :func:`held_out_own_fits` fits each held-out scan on its own (the same method, from
the start paint): its loss is what the film model can do for that stroke at best within the
budget, the floor against which the fitted paint's prediction is read.

``fit.toml``: ``[target] images = ["a.png", "b.png", …]`` (instead of ``image``; each loaded
with the same other [target] keys) for a ``film_stroke`` scene builds the joint problem;
``[fit] held_out = ["c.png", …]`` the held-out report (params.json ``"held_out"``);
``held_out_own = true`` adds each held-out scan's own fit (``held_out_iterations``, default the
fit's ``iterations``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .film_fit import FilmFitProblem, jitted_by_name

# the settings every member must share (the joint problem reports them once)
SHARED = ("film_seconds", "film_tries", "layer", "normalise", "levels")


def _first(name: str) -> property:
    """A read-only attribute of the first member (one the members share)."""
    return property(lambda self: getattr(self.members[0], name))


@dataclass
class JointFilmProblem:
    """Several :class:`~jaxpaint.inverse.film_fit.FilmFitProblem` s (one per scan: its own
    deposit, grid and target) fitted with one paint: Eq. 43. ``names`` label the members
    (their image files); the members' ``space`` must be the same :class:`ParamSpace`."""

    members: tuple[FilmFitProblem, ...]
    names: tuple[str, ...] = ()
    about: dict = field(default_factory=dict)  # params.json's "film": each member's deposit and grid
    drying: tuple | None = None
    stability: dict = field(default_factory=dict)

    def __post_init__(self):
        self.members = tuple(self.members)
        if not self.members:
            raise ValueError("a joint fit needs at least one member problem")
        self.names = tuple(self.names) or tuple(f"member {i}" for i in range(len(self.members)))
        if len(self.names) != len(self.members):
            raise ValueError(f"{len(self.names)} names for {len(self.members)} members")
        first = self.members[0]
        for name, m in zip(self.names, self.members):
            if m.space != first.space:
                raise ValueError(f"joint fit: {name} fits {m.space}, the first member {first.space}; "
                                 "the members must share one parameter space")
            for key in SHARED + ("loss_weights",):
                if getattr(m, key) != getattr(first, key):
                    raise ValueError(f"joint fit: {name} has {key} = {getattr(m, key)!r}, the first member "
                                     f"{getattr(first, key)!r}")
        if not self.about:
            self.about = {"members": [{"image": n, **m.about} for n, m in zip(self.names, self.members)]}
        self.target = np.concatenate([np.asarray(m.target, np.float64).ravel() for m in self.members])

    # ---- what run_fit, gauss_newton_std and verdicts read (FilmFitProblem's interface) -------
    # the first member's: space, loss weights and film settings are shared (__post_init__ checks);
    # extent and pixel size are the first scan's (its own grid)
    space = _first("space")
    loss_weights = _first("loss_weights")
    film_seconds = _first("film_seconds")
    film_tries = _first("film_tries")
    layer = _first("layer")
    normalise = _first("normalise")
    extent = _first("extent")
    pixel_size = _first("pixel_size")

    @property
    def steps(self) -> int:
        return self.film_tries

    @property
    def shape(self) -> tuple[int]:
        """The concatenated image's length (the target is the flattened members' targets)."""
        return (int(self.target.size),)

    def _concat(self, name: str, u):
        return jnp.concatenate([jnp.ravel(getattr(m, name)(u)) for m in self.members])

    def observe(self, u):
        """The members' dried images (kg/m²), each flattened, concatenated."""
        return self._concat("observe", u)

    def compared(self, u, target=None):
        """The members' compared images (each scaled to its own target's total where
        ``normalise``), flattened and concatenated; ``target`` must be None (each member
        compares with its own)."""
        if target is not None:
            raise ValueError("a joint problem compares each member with its own target")
        return self._concat("compared", u)

    def compare(self, u, target=None):
        return self.compared(u, target), None

    def residuals(self, u, target=None):
        """Eq. 43: the members' residual vectors concatenated, |r|² = Σ_i L_i."""
        if target is not None:
            raise ValueError("a joint problem compares each member with its own target")
        return self._concat("residuals", u)

    def loss(self, u, target=None):
        """Eq. 43: the sum of the members' image losses (dimensionless)."""
        if target is not None:
            raise ValueError("a joint problem compares each member with its own target")
        return sum(m.loss(u) for m in self.members)

    def member_losses(self, u) -> dict[str, float]:
        """Each member's loss L_i at ``u`` (its own compiled loss)."""
        return {n: float(m.jitted("loss")(jnp.asarray(u))) for n, m in zip(self.names, self.members)}

    def jitted(self, name: str):
        """The compiled ``"loss"``, ``"value_and_grad"``, ``"residuals"`` or ``"observe"``."""
        return jitted_by_name(self, name)


def held_out_losses(problem, held: dict[str, FilmFitProblem], u_fit, start: dict[str, float]) -> dict[str, dict]:
    """``{name: {"fitted_paint_loss", "default_paint_loss"}}``: each held-out scan's image loss
    (:meth:`FilmFitProblem.loss`, the fit's own loss; dimensionless) with its own footprint
    carried wet to dry by the fitted paint (coordinates ``u_fit`` of ``problem.space``) and by
    the start paint ``start`` (values). A held-out problem fits the same keys as ``problem``; its
    coordinates are mapped through values, so its search bounds need not match."""
    keys = problem.space.keys
    fitted = np.asarray(problem.space.values(jnp.asarray(u_fit)), np.float64)
    out = {}
    for name, h in held.items():
        if h.space.keys != keys:
            raise ValueError(f"held-out {name} fits {h.space.keys}, the fit {keys}")
        loss = h.jitted("loss")
        u_f = jnp.asarray(h.space.coords(fitted), jnp.float32)
        u_0 = jnp.asarray(h.space.coords([start[k] for k in keys]), jnp.float32)
        out[name] = {"fitted_paint_loss": _finite(loss(u_f)), "default_paint_loss": _finite(loss(u_0))}
    return out


def held_out_own_fits(held: dict[str, FilmFitProblem], start: dict[str, float], iterations: int, *,
                      method: str = "lm", tolerance=None, lr: float = 0.1, clip: float = 1.0,
                      jacobian: str = "ad", fd_step: float = 0.1, say=print) -> dict[str, dict]:
    """``{name: {"own_fit_loss", "own_fit_values", "own_fit_iterations", "own_fit_converged",
    "own_fit_stop_reason", "own_fit_bound"}}``: each held-out scan fitted on its own
    (:func:`~jaxpaint.inverse.fit.run_fit` on its own problem, the single-scan case of Eq. 43)
    from the start paint ``start`` (values) with the fit's ``method``, ``tolerance``, ``lr``,
    ``clip``, ``jacobian`` and ``fd_step`` and at most ``iterations`` iterations, without the Laplace std. ``own_fit_loss`` is
    its final loss (:meth:`FilmFitProblem.loss`, dimensionless; None when not finite),
    ``own_fit_values`` its parameter values (SI units of each key), ``own_fit_bound`` the search
    bound or stability limit a value ends on (None per key where none). ``say`` gets one line per
    scan when its fit ends."""
    from . import fit as fit_module  # looked up at call time (tests replace run_fit)

    out = {}
    for name, h in held.items():
        res = fit_module.run_fit(h, {k: start[k] for k in h.space.keys}, int(iterations), method=method,
                                 tolerance=tolerance, lr=lr, clip=clip, jacobian=jacobian, fd_step=fd_step,
                                 uncertainty=False, progress=False)
        out[name] = {"own_fit_loss": _finite(res.loss),
                     "own_fit_values": {k: float(res.values[k]) for k in h.space.keys},
                     "own_fit_iterations": int(res.iterations), "own_fit_converged": bool(res.converged),
                     "own_fit_stop_reason": res.stop_reason,
                     "own_fit_bound": {k: (res.bound or {}).get(k) for k in h.space.keys}}
        if say is not None:
            say(f"held out {name} fitted on its own: loss {_fmt(out[name]['own_fit_loss'])} after "
                f"{res.iterations} iterations ({res.stop_reason})")
    return out


def _fmt(v) -> str:
    return "NaN (not dry in film_tries)" if v is None else f"{v:.4g}"


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None  # a film that did not dry in its tries (null in params.json)


def held_out_lines(found: dict[str, dict]) -> list[str]:
    """One console line per held-out scan (with its own fit's loss where it was fitted alone)."""
    def own(v):
        return f", {_fmt(v['own_fit_loss'])} fitted on its own" if "own_fit_loss" in v else ""
    return [f"held out {n}: loss {_fmt(v['fitted_paint_loss'])} with the fitted paint, "
            f"{_fmt(v['default_paint_loss'])} with the start paint{own(v)}" for n, v in found.items()]


# ---- fit.toml ---------------------------------------------------------------------------------

def _files(value, where: str, fit_dir: Path) -> list[Path]:
    if not isinstance(value, list) or not value:
        raise ValueError(f"fit.toml {where} must list at least one image file, got {value!r}")
    paths = []
    for v in value:
        if not isinstance(v, str) or not v:
            raise ValueError(f"fit.toml {where}: {v!r} is not a file name")
        p = Path(v) if Path(v).is_absolute() else Path(fit_dir) / v
        if not p.exists():
            raise FileNotFoundError(f"fit.toml {where}: no file {p}")
        paths.append(p)
    twice = sorted({v for v in value if value.count(v) > 1})
    if twice:
        raise ValueError(f"fit.toml {where}: {', '.join(twice)} listed twice")
    return paths


def check_joint(cfg: dict, fit_dir: Path, film_start: bool):
    """``[target] images`` and ``[fit] held_out``: lists of existing, distinct image files, for a
    scene that starts in the film phase only; ``images`` replaces ``image``. ``[fit]
    held_out_own`` a boolean (true needs ``held_out``), ``held_out_iterations`` a whole number
    ≥ 1 (needs ``held_out_own = true``)."""
    tg, ft = cfg["target"], cfg["fit"]
    preset = cfg["scene"].get("preset")
    for key, where, table in (("images", "[target] images", tg), ("held_out", "[fit] held_out", ft)):
        if key not in table:
            continue
        if not film_start:
            raise ValueError(f"fit.toml {where}: only a scene that starts in the film phase (film_stroke) "
                             f"fits several scans or predicts held-out ones; {preset!r} does not")
        _files(table[key], where, fit_dir)
    if "images" in tg and "image" in tg:
        raise ValueError("fit.toml [target]: give either image (one scan) or images (a joint fit), not both")
    if "held_out" in ft:
        fitted = set(tg["images"]) if "images" in tg else {tg.get("image")}
        both = sorted(fitted & set(ft["held_out"]))
        if both:
            raise ValueError(f"fit.toml [fit] held_out: {', '.join(both)} is also fitted; a held-out scan is one "
                             "the fit does not see")
    own = ft.get("held_out_own", False)
    if not isinstance(own, bool):
        raise ValueError(f"fit.toml [fit] held_out_own must be true or false, got {own!r}")  # noqa: TRY004
    if own and "held_out" not in ft:
        raise ValueError("fit.toml [fit] held_out_own = true needs held_out (the scans to fit on their own)")
    if "held_out_iterations" in ft:
        n = ft["held_out_iterations"]
        if not own:
            raise ValueError("fit.toml [fit] held_out_iterations needs held_out_own = true")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"fit.toml [fit] held_out_iterations must be a whole number ≥ 1, got {n!r}")


def build_members(fit_dir: Path, cfg: dict, files, build_one) -> dict[str, tuple]:
    """``{file: build_one(target)}`` for each file of ``files``, each loaded as a
    :func:`~jaxpaint.inverse.targets.load_target` with ``cfg``'s other [target] keys."""
    from .targets import load_target

    tg = {k: v for k, v in cfg["target"].items() if k not in ("images", "image", "pixels")}
    return {f: build_one(load_target({**tg, "image": f}, base_dir=fit_dir).centred()) for f in files}


def joint_problem(built: dict[str, tuple]) -> tuple[JointFilmProblem, dict, object]:
    """(the joint problem, its start values, the first target) from ``{file: (problem, start, target)}``."""
    names = tuple(built)
    probs = [built[n][0] for n in names]
    starts = [built[n][1] for n in names]
    if any(s != starts[0] for s in starts):
        raise ValueError(f"joint fit: the scans give different start values {starts}")
    joint = JointFilmProblem(tuple(dataclasses.replace(p, space=probs[0].space) for p in probs), names)
    return joint, starts[0], built[names[0]][2]


def compare_figure(problem: JointFilmProblem, u, path: Path, caption: str | None = None):
    """compare.png of a joint fit: per member (a row) target, fit and fit − target."""
    from ..figures import subplots

    n = len(problem.members)
    fig, axs = subplots(n, 3, figsize=(12, 3.2 * n), squeeze=False)
    for row, (name, m) in zip(axs, zip(problem.names, problem.members)):
        sim = np.asarray(m.jitted("observe")(jnp.asarray(u)) if not m.normalise else m.compared(jnp.asarray(u)))
        tgt = np.asarray(m.target)
        ext = [v * 1e3 for v in m.extent]
        vmax = max(float(np.nanmax(tgt)), float(np.nanmax(sim)), 1e-30)
        lim = float(np.nanmax(np.abs(sim - tgt))) or 1.0
        for ax, img, title, cmap, lo, hi in ((row[0], tgt, f"{name}: target", "magma_r", 0, vmax),
                                             (row[1], sim, "fit", "magma_r", 0, vmax),
                                             (row[2], sim - tgt, "fit − target", "RdBu_r", -lim, lim)):
            im = ax.imshow(img, extent=ext, cmap=cmap, vmin=lo, vmax=hi)
            fig.colorbar(im, ax=ax, shrink=0.8)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
    fig.tight_layout()
    if caption:
        lines = caption.count("\n") + 1
        fig.subplots_adjust(bottom=min(0.4, (0.3 + 0.15 * lines) / (3.2 * n)))
        fig.text(0.01, 0.005, caption, fontsize=7, va="bottom", family="monospace")
    fig.savefig(path, dpi=100)
    return fig


__all__ = ["JointFilmProblem", "build_members", "check_joint", "compare_figure", "held_out_lines",
           "held_out_losses", "held_out_own_fits", "joint_problem"]
