"""Evidential fusion (bivo.models.fusion) against masses worked out by hand and independent references."""

from __future__ import annotations

import math
from functools import reduce

import numpy as np
import pytest
import torch

from bivo.data.grid import GridSpec, driver_grid, ego_grid
from bivo.models.fusion import (
    FusionConfig,
    cell_prior_masses,
    combine,
    combine_all,
    driver_coverage,
    driver_masses_in_ego,
    fuse,
    relative_evidence,
)

EGO = ego_grid()  # 80 x 80, x in [-20, 60), y in [-40, 40)
DRV = driver_grid()  # 20 x 30, x in [0, 30), y in [-10, 10)
OCC = 2

# Ego cell (40, 25): centre x = -20 + 25.5 = 5.5, y = 40 - 40.5 = -0.5, inside a driver grid posed
# at the ego origin (x in [0, 30), y in [-10, 10)).
CELL = (40, 25)
ORIGIN = [0.0, 0.0, 0.0]
#: People as Sensors' rule (p used as evidence as it is); "relative" mode is tested further down.
PAS = FusionConfig(mode="absolute")


def occluded(b: int | None = None) -> torch.Tensor:
    shape = EGO.shape if b is None else (b, *EGO.shape)
    return torch.full(shape, OCC, dtype=torch.uint8)


def const(*ps: float, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """One constant driver grid per p."""
    return torch.stack([torch.full(DRV.shape, p, dtype=dtype) for p in ps])


def t(x) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float64)


# --- hand-worked cases -----------------------------------------------------------------------------


def test_one_driver_on_an_occluded_cell():
    # p = 0.8, e = 0.95: m(O) = 0.76, m(F) = 0.19, m(Omega) = 0.05; the ego's occluded cell is
    # vacuous, so P = m(O) + m(Omega)/2 = 0.76 + 0.025 = 0.785.
    out = fuse(occluded(), const(0.8), [ORIGIN], None, EGO, DRV, PAS)
    assert out.dtype == torch.float32 and out.shape == EGO.shape
    assert out[CELL].item() == pytest.approx(0.785, abs=1e-6)
    m_o, m_f, m_om = driver_masses_in_ego(const(0.8), [ORIGIN], EGO, DRV, PAS)
    assert (m_o[(0, *CELL)].item(), m_f[(0, *CELL)].item(), m_om[(0, *CELL)].item()) == pytest.approx(
        (0.76, 0.19, 0.05), abs=1e-6
    )


def test_two_agreeing_drivers():
    # m1 (p = 0.8) = (O 0.76, F 0.19, Om 0.05); m2 (p = 0.7) = (O 0.665, F 0.285, Om 0.05).
    # K      = m1F m2O + m1O m2F = 0.19*0.665 + 0.76*0.285 = 0.12635 + 0.2166 = 0.34295
    # 1 - K  = 0.65705
    # num O  = 0.76*0.05 + 0.05*0.665 + 0.76*0.665 = 0.038 + 0.03325 + 0.5054 = 0.57665
    # num F  = 0.19*0.05 + 0.05*0.285 + 0.19*0.285 = 0.0095 + 0.01425 + 0.05415 = 0.0779
    # num Om = 0.05*0.05 = 0.0025       (0.57665 + 0.0779 + 0.0025 = 0.65705, as it must)
    # P      = (0.57665 + 0.0025/2) / 0.65705 = 0.5779 / 0.65705 = 0.87954
    want = (0.57665 / 0.65705, 0.0779 / 0.65705, 0.0025 / 0.65705)
    got = combine(t(0.76), t(0.19), t(0.05), t(0.665), t(0.285), t(0.05))
    assert [g.item() for g in got] == pytest.approx(want, abs=1e-12)
    got_all = combine_all(t([0.76, 0.665]), t([0.19, 0.285]), t([0.05, 0.05]))
    assert [g.item() for g in got_all] == pytest.approx(want, abs=1e-12)
    out = fuse(occluded(), const(0.8, 0.7), [ORIGIN, ORIGIN], None, EGO, DRV, PAS)
    assert out[CELL].item() == pytest.approx(0.5779 / 0.65705, abs=1e-6)
    assert out[CELL].item() > 0.785  # agreement sharpens the single-driver belief


def test_two_conflicting_drivers():
    # m1 (p = 0.9) = (O 0.855, F 0.095, Om 0.05); m2 (p = 0.1) = (O 0.095, F 0.855, Om 0.05).
    # K      = 0.095*0.095 + 0.855*0.855 = 0.009025 + 0.731025 = 0.74005 > 0
    # 1 - K  = 0.25995
    # num O  = 0.855*0.05 + 0.05*0.095 + 0.855*0.095 = 0.04275 + 0.00475 + 0.081225 = 0.128725
    # num F  = 0.095*0.05 + 0.05*0.855 + 0.095*0.855 = 0.128725 (mirror image)
    # num Om = 0.0025                     (0.128725 * 2 + 0.0025 = 0.25995)
    # P      = (0.128725 + 0.00125) / 0.25995 = 0.129975 / 0.25995 = 0.5
    want = (0.128725 / 0.25995, 0.128725 / 0.25995, 0.0025 / 0.25995)
    got = combine(t(0.855), t(0.095), t(0.05), t(0.095), t(0.855), t(0.05))
    assert [g.item() for g in got] == pytest.approx(want, abs=1e-12)
    got_all = combine_all(t([0.855, 0.095]), t([0.095, 0.855]), t([0.05, 0.05]))
    assert [g.item() for g in got_all] == pytest.approx(want, abs=1e-12)
    # Normalised after conflict, the ignorance mass is larger than either driver's 0.05 share
    # would suggest after agreement: 0.0025 / 0.25995 = 0.0096.
    assert got[2].item() == pytest.approx(0.0096172, abs=1e-6)
    out = fuse(occluded(), const(0.9, 0.1), [ORIGIN, ORIGIN], None, EGO, DRV, PAS)
    assert out[CELL].item() == pytest.approx(0.129975 / 0.25995, abs=1e-6)


def test_driver_partly_outside_the_ego_grid():
    # A driver at (50, 0, 0) covers ego x in [50, 80) x y in [-10, 10); the ego grid ends at
    # x = 60, so only ego columns 70..79 (centres 50.5..59.5) and rows 30..49 (centres 9.5..-9.5)
    # see it: 10 x 20 cells at 0.785 (p = 0.8, as in the first test); every other cell 0.5.
    for sample in ("bilinear", "nearest"):
        cfg = FusionConfig(sample=sample, mode="absolute")
        out = fuse(occluded(), const(0.8), [[50.0, 0.0, 0.0]], None, EGO, DRV, cfg)
        want = torch.full(EGO.shape, 0.5)
        want[30:50, 70:80] = 0.785
        torch.testing.assert_close(out, want, atol=1e-6, rtol=0)
        assert out[40, 69].item() == 0.5  # x = 49.5: just behind the driver's bumper, not covered
        assert out[29, 75].item() == 0.5  # y = 10.5: beside the driver grid
    # Entirely outside: nothing changes.
    out = fuse(occluded(), const(0.8), [[100.0, 0.0, 0.0]], None, EGO, DRV, PAS)
    assert bool((out == 0.5).all())


def test_ego_seen_cells_are_never_changed():
    rng = np.random.default_rng(1)
    obs = torch.as_tensor(rng.integers(0, 3, size=(3, *EGO.shape)), dtype=torch.uint8)
    d = 9
    probs = torch.as_tensor(rng.choice([0.0, 1.0, 0.3], size=(d, *DRV.shape)), dtype=torch.float32)
    poses = torch.as_tensor(np.c_[rng.uniform(-20, 40, d), rng.uniform(-20, 20, d), rng.uniform(-3, 3, d)])
    frame = torch.as_tensor(rng.integers(0, 3, d))
    out = fuse(obs, probs, poses, frame, EGO, DRV, FusionConfig(evidence=1.0, mode="absolute"))
    assert bool((out[obs == 0] == 0.0).all()) and bool((out[obs == 1] == 1.0).all())
    assert bool(((out[obs == 2] >= 0) & (out[obs == 2] <= 1)).all())


def test_frames_without_drivers_are_exactly_ego():
    obs = torch.as_tensor(np.random.default_rng(2).integers(0, 3, size=(2, *EGO.shape)), dtype=torch.uint8)
    want = torch.tensor([0.0, 1.0, 0.5])[obs.long()]
    empty = torch.zeros((0, *DRV.shape))
    assert torch.equal(fuse(obs, empty, torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), EGO, DRV, PAS), want)
    # A batch where only frame 1 has a driver: frame 0 stays exactly {0, 1, 0.5}.
    out = fuse(obs, const(0.8), [ORIGIN], [1], EGO, DRV, PAS)
    assert torch.equal(out[0], want[0])
    assert torch.equal(fuse(obs[0].numpy(), empty, np.zeros((0, 3)), None, EGO, DRV, PAS), want[0])


# --- geometry ------------------------------------------------------------------------------------


def test_pose_transform_lights_up_the_expected_ego_cell():
    # Driver frame at (10, 5, pi/2) in the ego frame: its +x points along ego +y. Hot driver cell
    # (row 4, col 7): centre x_d = 0 + 7.5 = 7.5, y_d = 10 - 4.5 = 5.5.
    # Ego: x = 10 + cos(pi/2)*7.5 - sin(pi/2)*5.5 = 4.5, y = 5 + sin(pi/2)*7.5 + cos(pi/2)*5.5 = 12.5
    # -> ego col = floor(4.5 + 20) = 24, row = floor(40 - 12.5) = 27.
    probs = torch.zeros((1, *DRV.shape))
    probs[0, 4, 7] = 1.0
    pose = [[10.0, 5.0, math.pi / 2]]
    out = fuse(occluded(), probs, pose, None, EGO, DRV, FusionConfig(sample="nearest", mode="absolute"))
    # Hot cell: 0.95 + 0.05/2 = 0.975; covered cold cells: 0 + 0.025; uncovered: 0.5.
    assert out[27, 24].item() == pytest.approx(0.975, abs=1e-6)
    assert [tuple(rc) for rc in (out > 0.5).nonzero().tolist()] == [(27, 24)]
    # The covered footprint: driver x in [0, 30) -> ego y in [5, 35) -> rows 5..34; driver
    # y in [-10, 10) -> ego x = 10 - y_d in (0, 20] -> columns 20..39.
    covered = out != 0.5
    want = torch.zeros(EGO.shape, dtype=torch.bool)
    want[5:35, 20:40] = True
    assert torch.equal(covered, want)


def _reference_sample(probs: np.ndarray, pose: np.ndarray, ego: GridSpec, drv: GridSpec, mode: str):
    """Numpy, float64: driver value at each ego cell centre, and coverage (independent of the module)."""
    xy = ego.cell_centers() - pose[:2]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    pts = np.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)
    rows, cols, inside = drv.points_to_cells(pts)
    h, w = drv.shape
    if mode == "nearest":
        val = probs[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)]
    else:
        # Continuous position in units of driver cell centres, clamped to the edge centres.
        fc = np.clip((pts[..., 0] - drv.x_min) / drv.resolution_m - 0.5, 0, w - 1)
        fr = np.clip((drv.y_max - pts[..., 1]) / drv.resolution_m - 0.5, 0, h - 1)
        c0, r0 = np.floor(fc).astype(int), np.floor(fr).astype(int)
        c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
        ac, ar = fc - c0, fr - r0
        val = (
            probs[r0, c0] * (1 - ar) * (1 - ac)
            + probs[r0, c1] * (1 - ar) * ac
            + probs[r1, c0] * ar * (1 - ac)
            + probs[r1, c1] * ar * ac
        )
    return val, inside


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_sampling_matches_a_numpy_reference_at_random_poses(mode):
    rng = np.random.default_rng(3)
    d = 6
    probs = rng.uniform(size=(d, *DRV.shape))
    poses = np.c_[rng.uniform(-20, 50, d), rng.uniform(-30, 30, d), rng.uniform(-math.pi, math.pi, d)]
    e = 0.9
    m_o, m_f, m_om = driver_masses_in_ego(
        torch.as_tensor(probs), torch.as_tensor(poses), EGO, DRV, FusionConfig(evidence=e, sample=mode, mode="absolute")
    )
    assert m_o.dtype == torch.float64
    for i in range(d):
        val, inside = _reference_sample(probs[i], poses[i], EGO, DRV, mode)
        assert inside.sum() > 50  # each pose covers a real part of the ego grid
        np.testing.assert_array_equal(m_om[i].numpy() == 1.0, ~inside)
        np.testing.assert_allclose(m_o[i].numpy(), np.where(inside, e * val, 0.0), atol=1e-12)
        np.testing.assert_allclose(m_f[i].numpy(), np.where(inside, e * (1 - val), 0.0), atol=1e-12)
    torch.testing.assert_close(m_o + m_f + m_om, torch.ones_like(m_o))


def test_bilinear_interpolates_between_driver_cell_centres():
    # p rises linearly along the driver's x: column c holds c / 29. A driver at (0.5, 0, 0) puts
    # ego centre x = k + 0.5 at x_d = k, halfway between driver centres k - 0.5 and k + 0.5, so the
    # sample is (p[k-1] + p[k]) / 2 = (k - 0.5) / 29. At x_d = 0 (ego x = 0.5, on the bumper line,
    # inside) the outer half cell clamps to column 0; x_d = 30 (ego x = 30.5) is outside.
    probs = (torch.arange(30, dtype=torch.float64) / 29).expand(1, 20, 30)
    m_o, _, m_om = driver_masses_in_ego(probs, [[0.5, 0.0, 0.0]], EGO, DRV, FusionConfig(evidence=1.0, mode="absolute"))
    row = m_o[0, 40]  # y = -0.5
    col_of = {x: int(x + 20 - 0.5) for x in (0.5, 10.5, 29.5, 30.5)}
    assert row[col_of[0.5]].item() == 0.0
    assert row[col_of[10.5]].item() == pytest.approx(9.5 / 29, abs=1e-12)
    assert row[col_of[29.5]].item() == pytest.approx(28.5 / 29, abs=1e-12)
    assert m_om[0, 40, col_of[0.5]].item() == 0.0 and m_om[0, 40, col_of[30.5]].item() == 1.0


# --- combination ---------------------------------------------------------------------------------

SETS = {"O": frozenset("O"), "F": frozenset("F"), "Om": frozenset("OF")}


def _powerset_dempster(m1: dict, m2: dict) -> dict:
    """Textbook Dempster's rule over focal sets (intersections), independent of the formulas."""
    out = {s: 0.0 for s in SETS.values()}
    conflict = 0.0
    for a, x in m1.items():
        for b, y in m2.items():
            if a & b:
                out[a & b] += x * y
            else:
                conflict += x * y
    return {s: v / (1 - conflict) for s, v in out.items()}


def test_combine_matches_the_powerset_rule_on_random_masses():
    rng = np.random.default_rng(4)
    masses = rng.dirichlet([1.0, 1.0, 1.0], size=(5, 50))  # 5 sources, 50 cells, (O, F, Om)
    mt = torch.as_tensor(masses)
    pair = combine(*mt[0].unbind(-1), *mt[1].unbind(-1))
    many = combine_all(*mt.unbind(-1))
    for cell in range(50):
        srcs = [{SETS[k]: masses[i, cell, j] for j, k in enumerate(("O", "F", "Om"))} for i in range(5)]
        want2 = _powerset_dempster(srcs[0], srcs[1])
        want5 = reduce(_powerset_dempster, srcs)
        for j, k in enumerate(("O", "F", "Om")):
            assert pair[j][cell].item() == pytest.approx(want2[SETS[k]], abs=1e-12)
            assert many[j][0, cell].item() == pytest.approx(want5[SETS[k]], abs=1e-12)


def test_total_conflict_gives_no_nan():
    # evidence = 1: p = 1 -> (1, 0, 0) and p = 0 -> (0, 1, 0); K = 1*1 + 0*0 = 1. Dempster's rule is
    # undefined; the documented rule returns the vacuous mass (0, 0, 1), so P = 0.5.
    got = combine(t(1.0), t(0.0), t(0.0), t(0.0), t(1.0), t(0.0))
    assert [g.item() for g in got] == [0.0, 0.0, 1.0]
    cfg = FusionConfig(evidence=1.0, mode="absolute")
    for sample in ("nearest", "bilinear"):
        out = fuse(occluded(), const(1.0, 0.0), [ORIGIN, ORIGIN], None, EGO, DRV, FusionConfig(1.0, sample, "absolute"))
        assert not bool(out.isnan().any()) and out[CELL].item() == 0.5
    # The rule applies to the joint combination: a third driver does not break the tie (any order).
    out = fuse(occluded(), const(1.0, 0.8, 0.0), [ORIGIN] * 3, None, EGO, DRV, cfg)
    assert out[CELL].item() == 0.5
    # Certain vs uncertain, e = 1: m1 = (1, 0, 0), m2 (p = 0.5) = (0.5, 0.5, 0); K = 0.5,
    # m(O) = (1*0 + 0*0.5 + 1*0.5) / 0.5 = 1 -> P = 1, kept just below 1 (an occluded cell).
    out = fuse(occluded(), const(1.0, 0.5), [ORIGIN, ORIGIN], None, EGO, DRV, cfg)
    assert out[CELL].item() == pytest.approx(1.0, abs=2e-6) and out[CELL].item() < 1.0
    # Fully uncovered cells stay 0.5 at e = 1 too (no 0 * log 0).
    assert out[0, 0].item() == 0.5
    many = combine_all(t([[1.0], [0.5], [0.0]]), t([[0.0], [0.5], [1.0]]), t([[0.0], [0.0], [0.0]]))
    assert [m.item() for m in many] == [0.0, 0.0, 1.0]


# --- batching, order, and the sequential reference -----------------------------------------------


def _random_batch(seed: int, b: int, d: int, dtype=torch.float32):
    rng = np.random.default_rng(seed)
    obs = torch.as_tensor(rng.choice(3, p=[0.2, 0.1, 0.7], size=(b, *EGO.shape)), dtype=torch.uint8)
    probs = torch.as_tensor(rng.uniform(size=(d, *DRV.shape)), dtype=dtype)
    # Most drivers clustered around the ego so that their grids overlap; the rest anywhere, also
    # half off the ego grid (the windowed scatter in `fuse` must clip them like the dense map).
    near = np.c_[rng.uniform(-5, 15, d), rng.uniform(-8, 8, d)]
    far = np.c_[rng.uniform(-45, 75, d), rng.uniform(-55, 55, d)]
    xy = np.where((np.arange(d) % 3 == 2)[:, None], far, near)
    poses = torch.as_tensor(np.c_[xy, rng.uniform(-math.pi, math.pi, d)], dtype=dtype)
    frame = torch.as_tensor(rng.integers(0, b - 1, d))  # the last frame has no driver
    return obs, probs, poses, frame


def _sequential_reference(obs, probs, poses, frame, cfg: FusionConfig) -> torch.Tensor:
    """Drivers fused one after another with the pairwise rule, as in People as Sensors."""
    m = driver_masses_in_ego(probs, poses, EGO, DRV, cfg)
    out = []
    for k in range(obs.shape[0]):
        acc = (torch.zeros(EGO.shape, dtype=probs.dtype),) * 2 + (torch.ones(EGO.shape, dtype=probs.dtype),)
        for i in (frame == k).nonzero().flatten().tolist():
            acc = combine(*acc, m[0][i], m[1][i], m[2][i])
        p = acc[0] + 0.5 * acc[2]
        out.append(torch.where(obs[k] == 2, p, (obs[k] == 1).to(p.dtype)))
    return torch.stack(out)


@pytest.mark.parametrize("sample", ["bilinear", "nearest"])
def test_vectorised_equals_the_sequential_reference(sample):
    obs, probs, poses, frame = _random_batch(5, b=4, d=14, dtype=torch.float64)
    cfg = FusionConfig(evidence=0.95, sample=sample, mode="absolute")
    want = _sequential_reference(obs, probs, poses, frame, cfg)
    got = fuse(obs, probs, poses, frame, EGO, DRV, cfg)
    assert ((want - 0.5).abs() > 0.2).sum() > 100  # the drivers really do move many cells
    torch.testing.assert_close(got, want.float(), atol=1e-6, rtol=0)
    got32 = fuse(obs, probs.float(), poses.float(), frame, EGO, DRV, cfg)
    torch.testing.assert_close(got32, want.float(), atol=1e-4, rtol=0)


def test_order_independence_and_batched_equals_per_frame():
    obs, probs, poses, frame = _random_batch(6, b=5, d=20)
    out = fuse(obs, probs, poses, frame, EGO, DRV, PAS)
    perm = torch.randperm(len(frame), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(fuse(obs, probs[perm], poses[perm], frame[perm], EGO, DRV, PAS), out, atol=1e-6, rtol=0)
    for k in range(obs.shape[0]):
        sel = frame == k
        single = fuse(obs[k], probs[sel], poses[sel], None, EGO, DRV, PAS)
        torch.testing.assert_close(single, out[k], atol=1e-6, rtol=0)
    assert torch.equal(out[-1], torch.tensor([0.0, 1.0, 0.5])[obs[-1].long()])


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="evidence"):
        FusionConfig(evidence=1.5)
    with pytest.raises(ValueError, match="sample"):
        FusionConfig(sample="cubic")
    with pytest.raises(ValueError, match="driver_probs"):
        fuse(occluded(), torch.zeros(1, 30, 20), [ORIGIN], None, EGO, DRV, PAS)
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        fuse(occluded(), const(1.5), [ORIGIN], None, EGO, DRV, PAS)
    with pytest.raises(ValueError, match="codes"):
        fuse(torch.full(EGO.shape, 3, dtype=torch.uint8), const(0.5), [ORIGIN], None, EGO, DRV, PAS)
    with pytest.raises(ValueError, match="frame_index is required"):
        fuse(occluded(2), const(0.5), [ORIGIN], None, EGO, DRV, PAS)
    with pytest.raises(ValueError, match="frame_index must be in"):
        fuse(occluded(2), const(0.5), [ORIGIN], [2], EGO, DRV, PAS)


# --- "relative" mode: likelihoods over the driver rate, the cell prior once -------------------------


def test_relative_one_driver_by_hand():
    # r = pi = 0.5, p = 0.8, e = 0.95: l = 0.8 (odds 4 / 1), driver m = (0.76, 0.19, 0.05), prior (0.5, 0.5, 0).
    # K      = m1F m2O + m1O m2F = 0.19*0.5 + 0.76*0.5 = 0.475;   1 - K = 0.525
    # num O  = 0.76*0 + 0.05*0.5 + 0.76*0.5 = 0.405;   num F = 0.19*0 + 0.05*0.5 + 0.19*0.5 = 0.12;   num Om = 0
    # P      = 0.405 / 0.525 = 0.771429 (no ignorance left: m(Omega) = 0)
    cfg = FusionConfig(driver_rate=0.5, cell_rate=0.5)
    got = combine(t(0.76), t(0.19), t(0.05), t(0.5), t(0.5), t(0.0))
    assert [g.item() for g in got] == pytest.approx((0.405 / 0.525, 0.12 / 0.525, 0.0), abs=1e-12)
    out = fuse(occluded(), const(0.8), [ORIGIN], None, EGO, DRV, cfg)
    assert out[CELL].item() == pytest.approx(0.405 / 0.525, abs=1e-6)
    # r = 0.2, p = 0.5: odds(l) = 1 / 0.25 = 4, so l = 0.8 again and so is every mass.
    out = fuse(occluded(), const(0.5), [ORIGIN], None, EGO, DRV, FusionConfig(driver_rate=0.2, cell_rate=0.5))
    assert out[CELL].item() == pytest.approx(0.405 / 0.525, abs=1e-6)
    assert relative_evidence(t(0.5), 0.2).item() == pytest.approx(0.8, abs=1e-12)
    # Uncovered cells stay exactly 0.5: the prior only comes with a driver.
    assert out[0, 0].item() == 0.5 and int((out == 0.5).sum()) == EGO.shape[0] * EGO.shape[1] - 600


def test_relative_with_full_evidence_is_bayes_rule():
    # e = 1: P = sigmoid(logit pi + sum_i (logit p_i - logit r)). One driver with r = pi gives p back.
    logit = lambda x: math.log(x / (1 - x))  # noqa: E731
    cfg = FusionConfig(evidence=1.0, driver_rate=0.1, cell_rate=0.1)
    out = fuse(occluded(), const(0.3), [ORIGIN], None, EGO, DRV, cfg)
    assert out[CELL].item() == pytest.approx(0.3, abs=1e-6)
    cfg = FusionConfig(evidence=1.0, driver_rate=0.06, cell_rate=0.04)
    out = fuse(occluded(), const(0.3, 0.02, 0.5), [ORIGIN] * 3, None, EGO, DRV, cfg)
    z = logit(0.04) + sum(logit(p) - logit(0.06) for p in (0.3, 0.02, 0.5))
    assert out[CELL].item() == pytest.approx(1 / (1 + math.exp(-z)), abs=1e-6)


def test_uninformative_drivers_leave_the_prior_where_absolute_mode_overcounts():
    # Four drivers predicting the average p = r = 0.06. Absolute mode: each q(O) = 1 - 0.95*0.94 = 0.107,
    # q(F) = 1 - 0.95*0.06 = 0.943, q(Om) = 0.05; Q_O = 0.107^4 = 1.3108e-4, Q_F = 0.943^4 = 0.790757,
    # Q_Om = 6.25e-6, Z = 0.790882, P = (Q_O - Q_Om + Q_Om/2) / Z = 1.2796e-4 / 0.790882 = 1.618e-4.
    out = fuse(occluded(), const(*[0.06] * 4), [ORIGIN] * 4, None, EGO, DRV, PAS)
    assert out[CELL].item() == pytest.approx(1.618e-4, rel=1e-3)
    # Relative mode: l = 1/2, factor q(O)/q(F) = 1 per driver, so P = pi however many drivers.
    for n in (1, 4):
        cfg = FusionConfig(driver_rate=0.06, cell_rate=0.043)
        out = fuse(occluded(), const(*[0.06] * n), [ORIGIN] * n, None, EGO, DRV, cfg)
        assert out[CELL].item() == pytest.approx(0.043, abs=1e-6)


@pytest.mark.parametrize("sample", ["bilinear", "nearest"])
def test_relative_equals_pairwise_dempster_with_the_prior(sample):
    obs, probs, poses, frame = _random_batch(8, b=4, d=14, dtype=torch.float64)
    cfg = FusionConfig(evidence=0.9, sample=sample, driver_rate=0.07, cell_rate=0.05)
    m = driver_masses_in_ego(probs, poses, EGO, DRV, cfg)
    # The likelihood masses, built from the sampled p (absolute masses at e = 1 are p where covered):
    # p is interpolated first, then turned into l = relative_evidence(p).
    p_s, _, om_s = driver_masses_in_ego(probs, poses, EGO, DRV, FusionConfig(1.0, sample, "absolute"))
    inside = om_s == 0
    ell = relative_evidence(p_s, 0.07)
    ref = (torch.where(inside, 0.9 * ell, 0.0), torch.where(inside, 0.9 * (1 - ell), 0.0),
           torch.where(inside, 0.1, 1.0).double())
    for a, b in zip(m, ref):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    want = []
    for k in range(obs.shape[0]):
        acc = (torch.zeros(EGO.shape, dtype=torch.float64),) * 2 + (torch.ones(EGO.shape, dtype=torch.float64),)
        ids = (frame == k).nonzero().flatten().tolist()
        for i in ids:
            acc = combine(*acc, m[0][i], m[1][i], m[2][i])
        covered = (m[2][ids] < 1).any(0) if ids else torch.zeros(EGO.shape, dtype=torch.bool)
        acc = combine(*acc, *cell_prior_masses(covered, 0.05))
        p = acc[0] + 0.5 * acc[2]
        want.append(torch.where(obs[k] == 2, p, (obs[k] == 1).to(p.dtype)))
    want = torch.stack(want)
    got = fuse(obs, probs, poses, frame, EGO, DRV, cfg)
    torch.testing.assert_close(got, want.float(), atol=1e-6, rtol=0)
    occl = obs == 2
    assert bool(((got[occl] > 0) & (got[occl] < 1)).all())  # occluded never becomes "seen"
    assert torch.equal(got[-1], torch.tensor([0.0, 1.0, 0.5])[obs[-1].long()])  # no drivers: the ego alone


def test_driver_coverage_matches_the_dense_masses():
    _, probs, poses, frame = _random_batch(9, b=3, d=10)
    cov = driver_coverage(poses, frame, 3, EGO, DRV)
    _, _, m_om = driver_masses_in_ego(probs, poses, EGO, DRV, FusionConfig(sample="nearest", mode="absolute"))
    want = torch.stack([(m_om[frame == k] < 1).any(0) for k in range(3)])
    assert torch.equal(cov, want) and int(cov.sum()) > 600


def test_relative_mode_needs_its_rates():
    with pytest.raises(ValueError, match="driver_rate must be set"):
        fuse(occluded(), const(0.5), [ORIGIN], None, EGO, DRV, FusionConfig(cell_rate=0.1))
    with pytest.raises(ValueError, match="cell_rate must be set"):
        fuse(occluded(), const(0.5), [ORIGIN], None, EGO, DRV, FusionConfig(driver_rate=0.1))
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="in \\(0, 1\\)"):
            FusionConfig(driver_rate=bad)
    with pytest.raises(ValueError, match="mode"):
        FusionConfig(mode="bayes")
    assert not FusionConfig().resolved and FusionConfig(mode="absolute").resolved


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    obs, probs, poses, frame = _random_batch(7, b=3, d=12)
    cpu = fuse(obs, probs, poses, frame, EGO, DRV, PAS)
    gpu = fuse(obs.cuda(), probs.cuda(), poses.cuda(), frame.cuda(), EGO, DRV, PAS)
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-5, rtol=0)


def test_occluded_cells_never_read_as_seen():
    # Twelve certain drivers: P would round to exactly 1 (or reach 0 at e = 1) in float32; an
    # occluded cell must stay strictly inside (0, 1), which is how the generators tell it from seen.
    from bivo.models.fusion import FUSED_MIN

    for p, e in ((1.0, 0.95), (0.0, 1.0), (1.0, 1.0)):
        cfg = FusionConfig(evidence=e, driver_rate=0.06, cell_rate=0.04)
        out = fuse(occluded(), const(*[p] * 12), [ORIGIN] * 12, None, EGO, DRV, cfg)
        lo, hi = torch.tensor([FUSED_MIN, 1.0 - FUSED_MIN], dtype=torch.float32).tolist()
        assert lo <= out[CELL].item() <= hi
        assert 0.0 < out[CELL].item() < 1.0
        assert (out[CELL].item() > 0.5) == (p == 1.0)
