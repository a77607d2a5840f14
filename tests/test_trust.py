"""What a review of the solver and the fit found wrong, each pinned by a test that failed
before its fix: updates that wrote garbage or half a model, a start filter that compared a
distance with a squared one, a target's flags that depended on its batch-mates, state that
followed the file rather than the model, a compiled path that hid bugs, float32 fits that took
rank-deficient designs, unbounded memory, too few starts over wide ranges, bad rows of a log
averaged in silently, a status that claimed a proof, and a coarse path's continuous steps
flagged as jumps."""

from __future__ import annotations

import copy
import math
import warnings

import pytest
import torch

import torch_psom.fit.selection
import torch_psom.ik.compiled
import torch_psom.ik.driver
from torch_psom import ClassicIK, CompositeIK, IKStatus, plan, robots
from torch_psom.experiments import draw_targets, learn, peak_tensor_mb
from torch_psom.fit import Undetermined
from torch_psom.ik.starts import diverse
from torch_psom.pose import frame_errors
from torch_psom.virtual import VirtualSplit


@pytest.fixture(scope="module")
def puma_27(puma) -> CompositeIK:
    return learn("composite", puma, 3)


def state(model: CompositeIK) -> list[torch.Tensor]:
    return [t.clone() for t in (*(p.weights for p in model.psoms), *model.factors)]


def unchanged(model: CompositeIK, before: list[torch.Tensor]) -> bool:
    return all(torch.equal(a, b) for a, b in zip(before, state(model), strict=True))


# ---------------------------------------------------------------------------- updates


def test_an_update_the_movements_cannot_determine_is_refused_and_changes_nothing(
    puma, puma_27
) -> None:
    worn = puma.perturbed(seed=2)
    moves = worn.random_joints(10, torch.Generator().manual_seed(1))  # 10 < 27 functions
    model = copy.deepcopy(puma_27)
    before = state(model)
    with pytest.raises(Undetermined, match=r"forget=0 the 10 movements folded in alone"):
        model.update(moves, *VirtualSplit(worn, 3).measure(moves), forget=0.0)
    assert unchanged(model, before) and model.fit_reports[0].updates == 0


def test_an_updates_own_arguments_are_checked_before_its_movements(puma, puma_27) -> None:
    outside = torch.full((3, 6), 100.0, dtype=torch.float64)  # joints far outside the ranges
    frames = torch.eye(4, dtype=torch.float64).expand(3, 4, 4)
    for forget in (2.0, -1, "x"):
        with pytest.raises(ValueError, match=r"forget: expected a number in \[0, 1\]"):
            puma_27.update(outside, frames, frames, forget=forget)  # type: ignore[arg-type]


def test_an_update_a_part_cannot_take_changes_no_part(puma, puma_27) -> None:
    first, second = puma_27.psoms
    model = CompositeIK(
        copy.deepcopy(first), copy.deepcopy(second), reports=copy.deepcopy(puma_27.reports),
        factors=[puma_27.factors[0], torch.zeros(0, 0, dtype=torch.float64)],
    )  # fmt: skip
    before = state(model)
    moves = plan.paired_grid(puma.joint_ranges, 3, 3)
    with pytest.raises(ValueError, match="PSOM 2 keeps no least-squares factor"):
        model.update(moves, *VirtualSplit(puma.perturbed(seed=2), 3).measure(moves))
    assert unchanged(model, before)  # robot A was not updated alone


def test_an_update_refreshes_what_the_reports_say(puma, puma_27) -> None:
    worn = puma.perturbed(seed=2)
    moves = worn.random_joints(60, torch.Generator().manual_seed(2))
    measured = VirtualSplit(worn, 3).measure(moves)
    blended = copy.deepcopy(puma_27).update(moves, *measured, forget=1.0)
    report = blended.fit_reports[0]
    # The old arm and the worn one disagree: the residual and the error estimate say so.
    assert report.movements == 87 and report.updates == 1
    assert report.residual_rms > 1e-4 and report.error_estimate > 1e-4
    assert blended.reach_defect() > 1e3 * puma_27.reach_defect()
    followed = copy.deepcopy(puma_27).update(moves, *measured, forget=0.0)
    assert followed.fit_reports[0].movements == 60 and followed.fit_reports[0].residual_rms < 1e-12


# ---------------------------------------------------------------------------- the solve


def test_further_starts_within_the_cover_are_all_tried(
    puma, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The filter compares a start's distance with the reach, not with its square."""
    model = learn("composite", puma, 4, basis="lagrange")
    setup = model._setup()
    reach = 0.3 * setup.cover  # a reach below 1, where the squared reach prunes far more
    monkeypatch.setattr(torch_psom.ik.driver, "COVER_SAFETY", 0.3)
    _, targets = draw_targets(puma, 200, seed=3)
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []
    multistart = torch_psom.ik.driver.multistart

    def recording(residual, starts_fn, *args, **kwargs):  # type: ignore[no-untyped-def]
        def starts(rows: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
            points, worth = starts_fn(rows, count)
            seen.append((rows, worth))
            return points, worth

        return multistart(residual, starts, *args, **kwargs)

    monkeypatch.setattr(torch_psom.ik.driver, "multistart", recording)
    model.solve(targets)
    search = setup.stored.search(targets, setup.relation.root_p, setup.starts)
    hopeful = torch.nonzero(search.closest(torch.arange(200)) <= reach).squeeze(1)
    checked = 0
    for rows, worth in seen:
        distance = search.starts(hopeful[rows], worth.shape[1])[1]
        assert torch.equal(worth, distance <= reach)
        checked += int(((distance > reach**2) & (distance <= reach)).sum())
    assert checked > 0  # starts the squared reach would have pruned were tried


def test_a_targets_answer_does_not_depend_on_its_batch_mates(puma) -> None:
    wide = puma.with_joint_ranges(torch.tensor([[-2.8, 2.8]] * 6, dtype=torch.float64))
    model = learn("composite", wide, 3, starts=32)  # restarts happen over these ranges
    _, targets = draw_targets(wide, 40, seed=4)
    alone = model.solve(targets)
    assert bool(alone.restarted.any())
    far = targets[:5].clone()
    far[:, :3, 3] *= 1e4  # 10 km away: its rounding is ten thousand times larger
    mixed = model.solve(torch.cat([targets, far]))
    for name in ("joints", "converged", "status", "iterations", "restarted", "tolerance"):
        assert torch.equal(getattr(mixed, name)[:40], getattr(alone, name)), name


def test_starts_follow_the_learned_ranges(puma) -> None:
    wide = puma.with_joint_ranges(
        torch.tensor([[-math.radians(160), math.radians(160)]] * 6, dtype=torch.float64)
    )
    model = learn("composite", wide, 3)  # 27 movements, the defaults
    assert model.starts == 128 and learn("composite", puma, 3).starts == 32
    _, targets = draw_targets(wide, 1000)
    assert float(model.solve(targets).converged.double().mean()) >= 0.995


def test_beyond_cover_is_never_said_of_a_reachable_target() -> None:
    """``BEYOND_COVER`` rests on a sampled cover, not a bound: reachable targets (the FK of
    joints in the ranges) of coarse, noisy and wide models are never flagged."""
    puma = robots.load("puma560")
    enlarged = robots.load("puma560", "enlarged")
    cases = [
        (puma, dict(q=2, basis="lagrange")),  # 8 movements
        (puma, dict(q=4, local=4, starts=1, position_weight=1.0)),  # the paper's LPSOM
        (puma, dict(q=3, position_sigma_mm=1.0, rotation_sigma_deg=0.1)),  # 1 mm sensors
        (enlarged, dict(q=2, basis="lagrange")),
    ]
    for robot, options in cases:
        q = options.pop("q")
        model = learn("composite", robot, q, **options)
        _, targets = draw_targets(robot, 1000, seed=5)
        assert not bool((model.solve(targets).status == IKStatus.BEYOND_COVER).any())
    assert IKStatus.UNREACHABLE is IKStatus.BEYOND_COVER  # the old name still works


# ---------------------------------------------------------------------------- state


def test_a_state_dict_loads_into_the_models_dtype(puma, puma_27) -> None:
    single = copy.deepcopy(puma_27).float()
    single.load_state_dict(puma_27.state_dict())
    assert all(f.dtype == torch.float32 for f in single.factors)
    moves = plan.paired_grid(puma.joint_ranges, 3, 3)
    F, F_I = VirtualSplit(puma, 3).measure(moves)
    single.update(moves.float(), F.float(), F_I.float())  # was: float64 factors, a dtype error


def test_caches_follow_the_dtype(puma, puma_27) -> None:
    model = copy.deepcopy(puma_27)
    _, targets = draw_targets(puma, 5)
    before = model.solve(targets)
    model.float()
    assert model.relation.root_p.dtype == torch.float32
    model.double()
    relation = model.relation
    assert relation.root_p.dtype == torch.float64
    assert all(part.weights.dtype == torch.float64 for part in relation.parts)
    after = model.solve(targets)
    torch.testing.assert_close(after.joints, before.joints, rtol=0, atol=1e-6)


def test_an_edit_of_a_psoms_weights_in_place_reaches_the_solve(puma, puma_27) -> None:
    """Before, the model's caches (its relation, stored poses) were keyed on the PSOMs'
    generation alone: an edit in place left the solve on the old weights."""
    model = copy.deepcopy(puma_27)
    _, targets = draw_targets(puma, 5)
    middle = puma.joint_ranges.mean(-1)
    before = model.forward_frames(middle)
    model.solve(targets)  # caches filled
    with torch.no_grad():
        model.psom_a.weights.mul_(1.001)
    fresh = copy.deepcopy(model)  # nothing cached
    fresh._cache.clear()
    assert not torch.equal(model.forward_frames(middle), before)
    assert torch.equal(model.forward_frames(middle), fresh.forward_frames(middle))
    assert torch.equal(model.solve(targets).joints, fresh.solve(targets).joints)


def test_the_constructor_checks_reports_factors_and_joint_types(puma_27) -> None:
    a, b = puma_27.psoms
    with pytest.raises(ValueError, match=r"reports: expected one per PSOM \(2\), got 1"):
        CompositeIK(a, b, reports=puma_27.reports[:1])
    with pytest.raises(ValueError, match=r"factors: expected one per PSOM \(2\), got 3"):
        CompositeIK(a, b, factors=[*puma_27.factors, puma_27.factors[0]])
    with pytest.raises(ValueError, match=r"factors\[1\]: expected \(36, 36\)"):
        CompositeIK(a, b, factors=[puma_27.factors[0], torch.zeros(5, 5, dtype=torch.float64)])
    with pytest.raises(ValueError, match=r"joint_types: expected 6 of 'revolute' or 'prismatic'"):
        CompositeIK(a, b, joint_types=["revolute"] * 5 + ["spherical"])


def test_a_bug_in_the_compiled_block_is_raised_not_hidden(
    puma, puma_27, monkeypatch: pytest.MonkeyPatch, graphs: list
) -> None:
    def broken(*args: object) -> object:
        def graph(*inputs: object) -> object:
            raise IndexError("a bug in the block")

        return graph

    monkeypatch.setattr(torch_psom.ik.compiled, "block", broken)
    with pytest.raises(IndexError, match="a bug in the block"):
        copy.deepcopy(puma_27).compile_solver(keep_slower=True)


def test_float32_fits_refuse_rank_deficient_designs(puma) -> None:
    joints = puma.random_joints(200, torch.Generator().manual_seed(0))
    joints[:, 5] = joints[:, 4]  # joint 6 always at joint 5's value
    F, F_I = VirtualSplit(puma, 3).measure(joints)
    for dtype in (torch.float64, torch.float32):
        with pytest.raises(Undetermined, match=r"robot B's basis .* rank deficient"):
            CompositeIK.fit(joints.to(dtype), F.to(dtype), F_I.to(dtype), 3, basis="fourier")


# ---------------------------------------------------------------------------- memory


def test_the_tensor_memory_measure_counts_what_is_alive_at_once() -> None:
    outside = torch.ones(1000, 1000)  # 4 MB allocated before: neither it nor its views count

    def work() -> torch.Tensor:
        kept = torch.ones(2000, 1000).view(-1)  # 8 MB, alive to the end through its view
        temporary = outside[:500] * 2  # 2 MB, freed at once
        del temporary
        torch.ones(1000, 1000)  # 4 MB at the peak
        return kept[:10]

    out, peak = peak_tensor_mb(work)
    assert peak == pytest.approx(12e6 / 2**20) and out.shape == (10,)


def test_spreading_further_starts_is_bounded_in_memory() -> None:
    g = torch.Generator().manual_seed(1)
    K = 512  # 4 x starts=128
    ia, ib = (torch.randint(0, 512, (4096, K), generator=g) for _ in range(2))
    pairs = (ia, ib, torch.rand(4096, K, generator=g).sort(-1).values)
    _, peak = peak_tensor_mb(lambda: diverse(pairs, 128))
    assert peak < 100  # 48 MB; at 1024 targets a block it took 1 GB


def test_further_starts_are_searched_as_many_as_a_round_asks_for(
    puma, puma_27, monkeypatch
) -> None:
    """A target's further starts are searched when a round asks for them, that round's count
    (times SPREAD, to spread them), not all the starts it may ever use: the exact search of 4 x
    128 pairs per target cost more than the solve over wide ranges."""
    from torch_psom.ik.starts import SPREAD, StoredPoses
    from torch_psom.pairs import PairIndex

    asked: list[int] = []
    search = PairIndex.search

    def counted(self: PairIndex, transforms: torch.Tensor, k: int):
        asked.append(k)
        return search(self, transforms, k)

    monkeypatch.setattr(PairIndex, "search", counted)
    relation = puma_27.relation
    starts = StoredPoses.of(relation).search(draw_targets(puma, 20)[1], relation.root_p, 128)
    rows = torch.arange(5)
    assert starts.starts(rows, 1)[0].shape == (5, 1, 6) and asked == [1]
    four = starts.starts(rows, 4)[0]
    assert four.shape == (5, 4, 6) and asked == [1, 4 * SPREAD]
    starts.starts(rows[:3], 4)  # found already: no search
    sixteen = starts.starts(rows, 16)[0]
    assert sixteen.shape == (5, 16, 6) and asked == [1, 4 * SPREAD, 16 * SPREAD]
    # The starts handed out keep their places: a round takes the ones after those it tried.
    assert torch.equal(sixteen[:, :4], four)
    assert all(len({tuple(p.tolist()) for p in row}) == 16 for row in sixteen)  # none twice


def test_the_cover_of_a_fine_classic_grid_is_bounded_in_memory(puma) -> None:
    model = learn("classic", puma, 5, basis="lagrange")  # 15625 anchors, 4096 cell centres
    _, peak = peak_tensor_mb(lambda: model._setup().cover)
    assert peak < 100  # 34 MB; at once the distances took 490 MB


# ---------------------------------------------------------------------------- bad rows


def bad_log(puma, what: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    joints = plan.paired_grid(puma.joint_ranges, 5, 3)  # 125 movements
    F, F_I = VirtualSplit(puma, 3).measure(joints)
    row = 17
    if what == "joint":
        joints = joints.clone()
        joints[row, 1] += 0.05  # a stale encoder reading, 0.05 rad off
    else:
        F = F.clone()
        F[row, 0, 3] += 0.005  # the tracker's frame 5 mm off
    return joints, F, F_I, row


@pytest.mark.parametrize("what", ["joint", "frame"])
def test_a_bad_row_is_named_and_left_out(puma, what: str) -> None:
    joints, F, F_I, row = bad_log(puma, what)
    with pytest.warns(
        UserWarning, match=rf"movement\(s\) {row} \([\d.]+ mm\) disagree .* left out"
    ):
        model = CompositeIK.fit(joints, F, F_I, 3)
    assert all(r.outliers == (row,) for r in model.fit_reports)
    assert model.fit_reports[0].outlier_residuals[0] > 1.0  # mm
    _, targets = draw_targets(puma, 200)
    result = model.solve(targets)
    assert float(frame_errors(puma.fk(result.joints), targets)[0].max()) < 1e-9
    with pytest.warns(UserWarning, match="kept"):
        kept = CompositeIK.fit(joints, F, F_I, 3, outliers="keep")
    assert kept.fit_reports[0].outliers == (row,)
    error = frame_errors(puma.fk(kept.solve(targets).joints), targets)[0]
    assert float(error.mean()) > 1e-3  # averaged in, as it was before


def test_noisy_but_consistent_logs_lose_no_row(puma) -> None:
    joints = plan.paired_grid(puma.joint_ranges, 8, 3)  # 512
    g = torch.Generator().manual_seed(2)
    F, F_I = VirtualSplit(puma, 3).measure(joints, 0.1, math.degrees(0.1 / 500), g)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model = CompositeIK.fit(joints, F, F_I, 3)
    assert all(r.outliers == () for r in model.fit_reports)


def test_a_flexible_arms_log_loses_no_row() -> None:
    """What the basis leaves of a flexible arm (micrometres, in a few regions) is no row's fault:
    with a floor at a sensor's resolution no row stands out (64 of 648 were left out before)."""
    arm = robots.load_flexible("puma560")
    grid = plan.paired_grid(arm.joint_ranges, 6, 3)
    payload = torch.tensor([0.0, 2.0, 5.0], dtype=torch.float64).repeat_interleave(len(grid))
    joints = grid.repeat(3, 1)
    F, F_I = VirtualSplit(arm, 3).measure(joints, payload=payload)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model = CompositeIK.fit(joints, F, F_I, 3, context=payload)
    assert all(r.outliers == () for r in model.fit_reports)


def test_more_rows_standing_out_than_a_log_has_bad_ones_are_all_kept() -> None:
    """One movement in seven under a 5 kg payload nobody recorded: more than a tenth of the log
    disagrees, which no few bad rows explain; every row is kept, and the warning says the model
    does not hold them (before, a tenth of the log was left out as bad)."""
    arm = robots.load_flexible("puma560")
    joints = arm.random_joints(300, torch.Generator().manual_seed(0))
    payload = torch.zeros(300, dtype=torch.float64)
    payload[::7] = 5.0
    F, F_I = VirtualSplit(arm, 3).measure(joints, payload=payload)
    with pytest.warns(UserWarning, match=r"more than 30 of the 300 .* every movement kept"):
        model = CompositeIK.fit(joints, F, F_I, 3)
    assert all(r.outliers == () and r.movements == 300 for r in model.fit_reports)


def test_a_bad_row_is_found_in_a_classic_fit_an_end_frame_fit_and_an_update(puma) -> None:
    grid = plan.full_grid(puma.joint_ranges, 4)  # 4096 movements, 729 functions
    F = puma.fk(grid)
    F[40, 1, 3] -= 0.004
    with pytest.warns(UserWarning, match=r"movement\(s\) 40 "):
        classic = ClassicIK.fit(grid, F, basis="fourier")
    assert classic.fit_report is not None and classic.fit_report.outliers == (40,)
    joints = puma.random_joints(60, torch.Generator().manual_seed(3))
    F = puma.fk(joints)
    F[40, 1, 3] -= 0.004
    with pytest.warns(UserWarning, match=r"movement\(s\) 40 "):
        chain = CompositeIK.fit(joints, F, ranges=puma.joint_ranges)
    assert chain.fit_reports[0].outliers == (40,)
    check = puma.random_joints(100, torch.Generator().manual_seed(4))
    assert float(frame_errors(chain.forward_frames(check), puma.fk(check))[0].max()) < 1e-9
    model = learn("composite", puma, 3)
    moves = puma.random_joints(60, torch.Generator().manual_seed(5))
    F, F_I = VirtualSplit(puma, 3).measure(moves)
    F[7, 2, 3] += 0.003
    with pytest.warns(UserWarning, match=r"movement\(s\) 7 "):
        model.update(moves, F, F_I)
    assert model.fit_reports[1].outliers == (7,) and model.fit_reports[1].movements == 27 + 59


def test_leaving_bad_rows_out_keeps_the_basis_chosen(puma, monkeypatch: pytest.MonkeyPatch) -> None:
    """Before, each bad row found refitted every part with the basis chosen again (every
    candidate): 20 bad rows in 700 movements made a fit 16 times slower."""
    moves = plan.paired_grid(puma.joint_ranges, 6, 3)  # 216 movements
    F, F_I = VirtualSplit(puma, 3).measure(moves)
    for row in (5, 50, 100):
        F[row, 0, 3] += 0.004
    solved = []
    design_solution = torch_psom.fit.selection.design_solution

    def counting(*args: object, **kwargs: object) -> object:
        solved.append(args[4])  # what the solution is of
        return design_solution(*args, **kwargs)

    monkeypatch.setattr(torch_psom.fit.selection, "design_solution", counting)
    with pytest.warns(UserWarning, match=r"movement\(s\) (5|50|100) .*, (5|50|100) .*, "):
        model = CompositeIK.fit(moves, F, F_I, 3)
    first = len(solved) - 3 * 2  # then one basis per part and bad row
    assert first >= 4 and len(set(solved[first:])) == 2  # the chosen basis of each part
    assert sorted(model.fit_reports[1].outliers) == [5, 50, 100]


def test_report_fields_mean_one_thing_in_every_kind_of_model(puma) -> None:
    """Before, a chain's movements counted its dropped rows (a linear fit's did not), an update
    of a chain reported its last solve's iterations, and a linear fit said no unknowns."""
    joints = puma.random_joints(60, torch.Generator().manual_seed(3))
    F = puma.fk(joints)
    F[40, 1, 3] -= 0.004
    with pytest.warns(UserWarning, match=r"movement\(s\) 40 "):
        chain = CompositeIK.fit(joints, F, ranges=puma.joint_ranges)
    report = chain.fit_reports[0]
    assert report.movements == 59 and report.equations == 6 * 59  # the rows kept
    assert report.unknowns == 4 * 6 + 6
    linear = learn("composite", puma, 3).fit_reports[0]  # 27 movements, 27 functions
    assert (linear.unknowns, linear.equations) == (27 * 9, 27 * 9)
    more = puma.random_joints(20, torch.Generator().manual_seed(6))
    updated = copy.deepcopy(chain).update(more, puma.fk(more))
    again = updated.fit_reports[0]
    assert again.movements == 59 + 20 and again.equations == 6 * 79 and again.updates == 1
    assert again.residual_rms < 1e-10  # at the update's movements, which the chain holds


# ---------------------------------------------------------------------------- paths


@pytest.mark.parametrize(
    ("step", "max_step", "most_solves"), [(0.3, 0.2, 8), (0.7, 0.2, 24), (0.3, 0.01, 31)]
)
def test_a_coarse_continuous_path_is_not_flagged_as_jumped(
    puma, puma_27, monkeypatch, step: float, max_step: float, most_solves: int
) -> None:
    """A straight joint line in steps longer than ``max_step``: each step is continuous, its
    sub-steps within ``max_step`` once the poses between are halved (or, for a ``max_step``
    finer than 1/16 of the way, shrinking as they are); before, every step was flagged
    jumped after 31 solves."""
    start = torch.tensor([-2.2, -3.4, -0.3, -1.5, -0.3, -1.4], dtype=torch.float64)
    direction = torch.tensor([1.0, 1, 1, 1, -1, 1], dtype=torch.float64)
    path = start + step * torch.arange(3, dtype=torch.float64)[:, None] * direction  # (3, 6)
    solves = []
    solve = puma_27.solve

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        solves.append(args[0])  # the targets of one solve
        return solve(*args, **kwargs)

    monkeypatch.setattr(puma_27, "solve", counted)
    solved = puma_27.solve_path(puma.fk(path), path[0], max_step=max_step)
    assert not bool(solved.jumped.any())
    torch.testing.assert_close(solved.steps, torch.tensor([0.0, step, step]).double())
    assert float((solved.result.joints - path).abs().max()) < 1e-9
    assert len(solves) <= 1 + 2 * most_solves  # the first target is where the path starts


@pytest.mark.parametrize("starts", [1, 32])
def test_starts_give_up_slow_progress_only_where_further_starts_may_follow(
    puma, starts: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With one start (the paper's Algorithm 2) the first start runs to its end; with more,
    every start gives up on slow progress (criteria.SLOW)."""
    from torch_psom.ik.criteria import SLOW

    model = learn("composite", puma, 3, starts=starts)
    seen: list[dict[str, object]] = []
    multistart = torch_psom.ik.driver.multistart

    def recording(*args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(kwargs)
        return multistart(*args, **kwargs)

    monkeypatch.setattr(torch_psom.ik.driver, "multistart", recording)
    model.solve(draw_targets(puma, 20, seed=3)[1])
    assert seen and all(
        kwargs.get("reduction_tolerance") == (SLOW if starts > 1 else None) for kwargs in seen
    )
