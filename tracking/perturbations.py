"""Named perturbation families of a robustness study: what differs between the planner's model
and the physics that judges a rollout.

A family is either a model edit (``System.variant``: PyMJCF edits of the MJCF that MuJoCo runs)
or a simulation effect (``Tracker``: latency, observation noise, wind, a push); a system adds
its own model edits (``System.model_edits``: the quadrotor's rotor thrust). The tracker
always plans and linearises with the nominal model. Each family has a nominal value and two
ranges of values, after Sunblaze's rl-generalization benchmark: ``in_range`` (for a scale,
within 25 % of nominal) and ``extreme`` (its outer bounds; the values outside ``in_range``,
25-50 % off for a scale). A family whose values are absolute (a friction, a force) has no
default range: a study names one for its system. Perturbations compose: ``perturb`` applies
any set of ``{family: value}`` at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optimal_control.errors import TrajmoeError

__all__ = ["FAMILIES", "Family", "perturb", "split_values", "variant_of"]

SPLITS = ("nominal", "in_range", "extreme")


@dataclass(frozen=True)
class Family:
    """One kind of perturbation.

    ``kind`` ``"edit"``: ``key`` is a ``System.variant`` keyword (``relative``: the value
    multiplies the nominal model's own, e.g. its timestep); ``"effect"``: ``key`` is a
    ``Tracker`` argument (latency in control periods, converted to whole physics steps;
    observation noise as a fraction of each state's spread, which the study measures along
    the exact solutions).
    """

    name: str
    kind: str
    key: str
    unit: str
    description: str
    nominal: float = 1.0
    in_range: tuple[float, float] | None = (0.75, 1.25)
    extreme: tuple[float, float] | None = (0.5, 1.5)
    relative: bool = False


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("mass", "edit", "mass_scale", "x nominal", "every body's mass and inertia"),
    Family("damping", "edit", "damping_scale", "x nominal", "every joint's damping"),
    Family("armature", "edit", "armature_scale", "x nominal", "every joint's armature"),
    Family("frictionloss", "edit", "frictionloss", "force", "dry friction of every joint",
           nominal=0.0, in_range=None, extreme=None),
    Family("gear", "edit", "gear_scale", "x nominal",
           "every actuator's gear (its force per unit of control)"),
    Family("force_range", "edit", "force_range_scale", "x nominal",
           "the actuators' strength limits (forcerange, a motor's ctrlrange)"),
    Family("friction", "edit", "friction_scale", "x nominal", "every geom's contact friction"),
    Family("timestep", "edit", "timestep", "x nominal", "MuJoCo's physics step",
           relative=True),
    Family("latency", "effect", "latency", "control periods",
           "delay from reading the state to the actuators", nominal=0.0,
           in_range=(0.0, 1.0), extreme=(0.0, 2.0)),
    Family("obs_noise", "effect", "obs_noise", "x state spread",
           "Gaussian noise on the state the feedback sees", nominal=0.0,
           in_range=(0.0, 0.02), extreme=(0.0, 0.05)),
    Family("wind", "effect", "wind", "acceleration",
           "a constant external acceleration of every body, perpendicular to gravity",
           nominal=0.0, in_range=None, extreme=None),
    Family("push", "effect", "push", "velocity",
           "one push at a random time: every body's velocity changed over a control period",
           nominal=0.0, in_range=None, extreme=None),
)}


def family(name: str, system=None) -> Family:
    """The family ``name``: a generic one (``FAMILIES``) or one of ``system``'s own model
    edits (``System.model_edits``)."""
    if name in FAMILIES:
        return FAMILIES[name]
    own = {} if system is None else system.model_edits
    if name not in own:
        extra = f"; {system.name}'s own: {', '.join(own)}" if own else ""
        raise TrajmoeError(f"unknown perturbation family {name!r} (known: "
                           f"{', '.join(FAMILIES)}{extra})")
    e = own[name]
    return Family(name, "edit", name, e.unit, e.description, e.nominal, e.in_range, e.extreme)


def check_ranges(fam: Family, in_range, extreme) -> tuple[tuple[float, float],
                                                         tuple[float, float]]:
    """The (in_range, extreme) of ``fam`` as float pairs; TrajmoeError when missing or not
    nested (lo <= nominal <= hi for in_range, extreme around it)."""
    if in_range is None or extreme is None:
        raise TrajmoeError(f"perturbation family {fam.name!r} ({fam.unit}) has no default "
                           f"range: give it one, e.g. [robustness.ranges] {fam.name} = "
                           f"{{ in_range = [{fam.nominal:g}, A], extreme = [{fam.nominal:g}, B] }}")
    pairs = []
    for what, pair in (("in_range", in_range), ("extreme", extreme)):
        try:
            lo, hi = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise TrajmoeError(f"perturbation family {fam.name!r}: {what} must be [low, high], "
                               f"got {pair!r}") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= fam.nominal <= hi):
            raise TrajmoeError(f"perturbation family {fam.name!r}: {what} [{lo:g}, {hi:g}] must "
                               f"hold the nominal value {fam.nominal:g}")
        pairs.append((lo, hi))
    (ilo, ihi), (elo, ehi) = pairs
    if not (elo <= ilo and ihi <= ehi and (elo < ilo or ihi < ehi)):
        raise TrajmoeError(f"perturbation family {fam.name!r}: extreme [{elo:g}, {ehi:g}] must "
                           f"reach beyond in_range [{ilo:g}, {ihi:g}] on at least one side")
    if fam.kind == "edit" and fam.key != "frictionloss" and elo <= 0:
        raise TrajmoeError(f"perturbation family {fam.name!r}: values must be > 0, got an "
                           f"extreme range from {elo:g}")
    if fam.nominal == 0.0 and elo < 0:
        raise TrajmoeError(f"perturbation family {fam.name!r}: values must be >= 0, got an "
                           f"extreme range from {elo:g}")
    return pairs[0], pairs[1]


def split_values(in_range, extreme, split: str, *, grid: int, draws: int,
                 rng: np.random.Generator) -> np.ndarray:
    """The values of ``split``: ``grid`` values at the centres of equal parts of its range,
    then ``draws`` seeded uniform values in it. ``in_range`` is [lo, hi]; ``extreme`` the
    values of its range outside ``in_range`` (both sides, by length)."""
    (ilo, ihi), (elo, ehi) = in_range, extreme
    parts = [(ilo, ihi)] if split == "in_range" else [p for p in ((elo, ilo), (ihi, ehi))
                                                       if p[1] > p[0]]
    lengths = np.array([hi - lo for lo, hi in parts])
    total = lengths.sum()

    def at(s):  # s in [0, 1] along the parts, by length
        s = np.asarray(s, dtype=float) * total
        out = np.empty_like(s)
        start = 0.0
        for (lo, _), length in zip(parts, lengths, strict=True):
            inside = (s >= start) & (s <= start + length)
            out[inside] = lo + (s[inside] - start)
            start += length
        return out

    return np.concatenate([at((np.arange(grid) + 0.5) / grid), at(rng.random(draws))])


def variant_of(system, values: dict[str, float]):
    """``system`` with the model edits among ``values`` (``{family: value}``) compiled into a
    variant (``System.variant``); ``system`` itself when there are none."""
    edits = {}
    for name, value in values.items():
        fam = family(name, system)
        if fam.kind == "edit":
            edits[fam.key] = value * float(system.model().opt.timestep) if fam.relative \
                else value
    return system.variant(**edits) if edits else system


def perturb(system, tracker, values: dict[str, float], *, state_scale=None):
    """``(physics system, tracker)`` under the perturbations ``values`` (``{family: value}``):
    the model edits compiled into a variant of ``system`` whose model the returned tracker
    simulates, the effects set on it (``state_scale`` (nx,): what an ``obs_noise`` fraction
    multiplies). The planning model stays ``tracker``'s."""
    effects = {}
    for name, value in values.items():
        fam = family(name, system)
        if fam.kind == "effect" and fam.key == "obs_noise":
            scale = np.ones(system.nx) if state_scale is None else np.asarray(state_scale)
            effects["obs_noise"] = value * scale
        elif fam.kind == "effect":
            effects[fam.key] = float(value)
    physics = variant_of(system, values)
    out = tracker.replace(model=None if physics is system else physics.model(), **{
        k: v for k, v in effects.items() if k != "latency"})
    if "latency" in effects:  # control periods in the physics steps of the model run
        out = out.replace(latency=int(round(effects["latency"] * out.physics_per_control)))
    return physics, out
