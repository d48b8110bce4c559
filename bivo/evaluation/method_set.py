"""The method sets compared: Table II's rows from a cache and an artifacts folder (:func:`plan_methods`), and
those a figure plans with (:func:`render_methods`)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bivo.data.cache import Cache, open_cache
from bivo.errors import BivoError
from bivo.evaluation.driver_sensor_heuristic import DriverSensorHeuristic
from bivo.evaluation.estimators import DEFAULT_PI_E_DEFINITION, estimate_pi_e
from bivo.evaluation.generator_model import GeneratorOcclusionModel
from bivo.evaluation.methods import SampledMethod
from bivo.evaluation.protocol import seed_name
from bivo.evaluation.truth_replay import ReplayOcclusionModel

#: Name of the extra Table II row whose samples are the true occluded road users (not a paper method).
UPPER_BOUND = "Upper bound (true occluded road users)"


def artifact_sets(artifacts: str | Path) -> list[tuple[int | None, Path]]:
    """[(seed or None, folder)]: ``artifacts`` itself when it holds generator/ or traj-cvae/, else its
    ``seed<S>/`` subfolders that do (ascending seeds)."""
    arts = Path(artifacts)

    def has(d: Path) -> bool:
        return any((d / sub / "model.json").is_file() for sub in ("generator", "traj-cvae"))

    if has(arts):
        return [(None, arts)]
    sets = sorted((int(m[1]), d) for d in (arts.iterdir() if arts.is_dir() else [])
                  if (m := re.fullmatch(r"seed(-?\d+)", d.name)) and has(d))
    if not sets:
        raise BivoError(f"no generator artifacts in {arts} (expected {arts}/generator and {arts}/traj-cvae from "
                        "bivo export, or seed<S>/generator ... per training)")
    return sets


def plan_methods(cache_path: str | Path, artifacts: str | Path, samples: int,
                 pi_e_definitions: Sequence[str] | None = None, upper_bound: bool = True) -> list[SampledMethod]:
    """Table II's learned methods from an artifacts folder (`artifact_sets`), the heuristic, the bound.

    Every sampled method weights its K samples ``pi_e / K`` with ``pi_e`` estimated on the
    training split (``bivo.evaluation.estimators.estimate_pi_e``) by the first of ``pi_e_definitions``
    (None: its default); each further definition adds BiVO rows "BiVO (pi_e <definition>)".
    With several artifact sets, each seed's rows are named "<method> [seed S]". ``upper_bound``
    adds a row whose "samples" are the frame's true occluded road users
    (``ReplayOcclusionModel.generator_subject``: every road-user class, full futures, start
    filter, same ``pi_e / K``): what a perfect generator would score.
    """
    c = open_cache(cache_path)
    defs = list(pi_e_definitions or [DEFAULT_PI_E_DEFINITION])
    grid, first = c.ego_grid, defs[0]
    pi_e = {d: estimate_pi_e(c, definition=d) for d in defs}
    methods = []
    for seed, arts in artifact_sets(artifacts):
        for sub, name in (("generator", "BiVO"), ("traj-cvae", "Trajectory CVAE")):
            if not (arts / sub / "model.json").is_file():
                continue
            variants = defs if sub == "generator" else [first]
            for d in variants:
                label = name if d == first else f"{name} (pi_e {d})"
                model = GeneratorOcclusionModel(arts / sub, grid, samples)
                methods.append(SampledMethod(seed_name(label, seed), model, pi_e[d], grid=grid, pi_e_definition=d))
    kw: dict[str, Any] = {"grid": grid, "pi_e_definition": first}
    if c.fused is not None:
        methods.append(SampledMethod("DriverSensor", DriverSensorHeuristic.from_cache(c), pi_e[first], **kw))
    if upper_bound:
        bound = ReplayOcclusionModel.generator_subject(list(c.attrs["category_names"]))
        methods.append(SampledMethod(UPPER_BOUND, bound, pi_e[first], **kw))
    return methods


def render_methods(cache: Cache, artifacts: str | Path | None, samples: int) -> list[SampledMethod]:
    """The methods a figure plans with (Oracle and Occlusion agnostic are added by the renderer).

    With ``artifacts``: :func:`plan_methods` (BiVO, the Trajectory CVAE when present, the
    DriverSensor heuristic when the cache has M_ego; not its rows that sample the true hidden
    agents); the folder must hold ``generator/``. Without: the DriverSensor heuristic when the
    cache has M_ego, else none. Bad input raises `BivoError` naming `bivo render`'s options.
    """
    if artifacts is None:
        if cache.fused is None:
            return []
        return [SampledMethod("DriverSensor", DriverSensorHeuristic.from_cache(cache), estimate_pi_e(cache),
                              grid=cache.ego_grid)]
    arts = Path(artifacts)
    if not arts.is_dir():
        raise BivoError(f"--artifacts {arts}: no such folder")
    if not (arts / "generator" / "model.json").is_file():
        raise BivoError(f"--artifacts {arts}: no BiVO model (expected {arts / 'generator'} from bivo export)")
    if cache.fused is None:
        raise BivoError(f"{cache.location}: BiVO is conditioned on fused/ego_ogm (M_ego), which this cache lacks; "
                        "run bivo fuse first, or render without --artifacts")
    # Rows that sample the truth (the "upper bound" of bivo evaluate plan) are left out: the figure
    # shows where the models put the hidden agents, next to where they really were.
    return [m for m in plan_methods(cache.location, arts, samples)
            if not isinstance(getattr(m, "model", None), ReplayOcclusionModel)]
