"""Every public entry point refuses bad input with the argument's name, what was expected and
what arrived; targets out of reach are not errors."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from torch_psom import PSOM, ClassicIK, CompositeIK, nodes, plan
from torch_psom.experiments import draw_targets
from torch_psom.virtual import VirtualSplit

F64 = torch.float64


@pytest.fixture(scope="module")
def setup(puma):
    joints = plan.paired_grid(puma.joint_ranges, 3, 3)
    end, mid = VirtualSplit(puma, 3).measure(joints)
    model = CompositeIK.fit(joints, end, mid, k=3)
    psom = model.psom_a
    _, targets = draw_targets(puma, 4)
    return {"puma": puma, "joints": joints, "end": end, "mid": mid, "model": model,
            "psom": psom, "targets": targets}  # fmt: skip


def edit(T: torch.Tensor, fn: Callable[[torch.Tensor], None]) -> torch.Tensor:
    T = T.clone()
    fn(T)
    return T


def nan_at(index: tuple[int, ...]) -> Callable[[torch.Tensor], None]:
    def put(T: torch.Tensor) -> None:
        T[index] = float("nan")

    return put


def scale_rotation(T: torch.Tensor) -> None:
    T[0, :3, :3] *= 1.01  # not orthonormal


def mirror(T: torch.Tensor) -> None:
    T[1, :3, 0] *= -1  # orthonormal, det -1


def bottom_row(T: torch.Tensor) -> None:
    T[2, 3, 0] = 0.5


CASES = [  # call(setup), error type, message pattern
    pytest.param(
        lambda s: PSOM(torch.zeros(3), torch.zeros(3, 2)),
        TypeError,
        r"bases: expected a non-empty sequence",
        id="psom-nodes-not-a-sequence",
    ),
    pytest.param(
        lambda s: PSOM([torch.zeros(1, dtype=F64)], torch.zeros(1, 2, dtype=F64)),
        ValueError,
        r"nodes\[0\]: expected at least 2 nodes",
        id="psom-one-node",
    ),
    pytest.param(
        lambda s: PSOM([torch.tensor([0.0, 2.0, 1.0], dtype=F64)], torch.zeros(3, 2, dtype=F64)),
        ValueError,
        r"nodes\[0\]: expected strictly increasing",
        id="psom-nodes-not-increasing",
    ),
    pytest.param(
        lambda s: PSOM([torch.arange(3)], torch.zeros(3, 2)),
        TypeError,
        r"nodes\[0\]: expected a floating-point tensor, got dtype torch.int64",
        id="psom-integer-nodes",
    ),
    pytest.param(
        lambda s: PSOM([nodes(0.0, 1.0, 3)], torch.zeros(4, 2, dtype=F64)),
        ValueError,
        r"weights: expected shape \(3, 'd'\).*got \(4, 2\)",
        id="psom-weights-shape",
    ),
    pytest.param(
        lambda s: PSOM([nodes(0.0, 1.0, 3)], torch.zeros(3, 2)),
        ValueError,
        r"weights: expected dtype torch.float64.*got dtype torch.float32",
        id="psom-mixed-dtypes",
    ),
    pytest.param(
        lambda s: PSOM([nodes(0.0, 1.0, 3)], torch.full((3, 2), float("nan"), dtype=F64)),
        ValueError,
        r"weights: expected finite values",
        id="psom-nan-weights",
    ),
    pytest.param(
        lambda s: PSOM([nodes(0.0, 1.0, 3)], torch.zeros(3, 2, dtype=F64), local=1),
        ValueError,
        r"local: expected an int >= 2, got 1",
        id="psom-local-1",
    ),
    pytest.param(
        lambda s: s["psom"](torch.zeros(5, 2, dtype=F64)),
        ValueError,
        r"s: expected shape \(\.\.\., 3\), got \(5, 2\)",
        id="psom-forward-shape",
    ),
    pytest.param(
        lambda s: s["psom"](torch.zeros(5, 3, dtype=torch.int32)),
        TypeError,
        r"s: expected a floating-point tensor",
        id="psom-forward-integer",
    ),
    pytest.param(
        lambda s: s["psom"](torch.zeros(0, 3, dtype=F64)),
        ValueError,
        r"s: expected a non-empty tensor",
        id="psom-forward-empty",
    ),
    pytest.param(
        lambda s: s["psom"](torch.zeros(5, 3)),
        ValueError,
        r"s: expected dtype torch.float64 on cpu",
        id="psom-forward-float32",
    ),
    pytest.param(
        lambda s: s["psom"].complete(torch.zeros(2, 9, dtype=F64), -torch.ones(9, dtype=F64)),
        ValueError,
        r"p: expected non-negative weights",
        id="psom-complete-negative-p",
    ),
    pytest.param(
        lambda s: s["psom"].best_match(torch.zeros(2, 8, dtype=F64), torch.ones(9, dtype=F64)),
        ValueError,
        r"x: expected shape \(\.\.\., 9\), got \(2, 8\)",
        id="psom-best-match-shape",
    ),
    pytest.param(
        lambda s: s["puma"].fk(torch.zeros(4, 5, dtype=F64)),
        ValueError,
        r"joints: expected shape \(\.\.\., 6\), got \(4, 5\)",
        id="robot-fk-joint-count",
    ),
    pytest.param(
        lambda s: s["puma"].fk(torch.full((2, 6), float("nan"), dtype=F64)),
        ValueError,
        r"joints: expected finite values",
        id="robot-fk-nan",
    ),
    pytest.param(
        lambda s: s["puma"].fk(torch.zeros(2, 6, dtype=torch.int64)),
        TypeError,
        r"joints: expected a floating-point tensor",
        id="robot-fk-integer",
    ),
    pytest.param(
        lambda s: VirtualSplit(s["puma"], 6),
        ValueError,
        r"k: expected 1 <= k <= 5 for 6 joints, got 6",
        id="split-k-out-of-range",
    ),
    pytest.param(
        lambda s: VirtualSplit(s["puma"], 3, torch.eye(3, dtype=F64)),
        ValueError,
        r"offset: expected shape \(4, 4\)",
        id="split-offset-shape",
    ),
    pytest.param(
        lambda s: VirtualSplit(s["puma"], 3).measure(s["joints"], position_sigma_mm=0.1),
        ValueError,
        r"generator: expected a torch.Generator",
        id="split-noise-without-generator",
    ),
    pytest.param(
        lambda s: plan.full_grid(s["puma"].joint_ranges, 1),
        ValueError,
        r"q: expected an int >= 2, got 1",
        id="plan-q-1",
    ),
    pytest.param(
        lambda s: plan.full_grid(s["puma"].joint_ranges, [3, 3]),
        ValueError,
        r"q: expected an int or 6 ints",
        id="plan-q-count",
    ),
    pytest.param(
        lambda s: plan.paired_grid(s["puma"].joint_ranges, 3, 0),
        ValueError,
        r"k: expected an int >= 1, got 0",
        id="plan-k",
    ),
    pytest.param(
        lambda s: plan.full_grid(torch.zeros(6, 3, dtype=F64), 3),
        ValueError,
        r"joint_ranges: expected shape \(\*, 2\)|joint_ranges: expected shape",
        id="plan-ranges-shape",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"].long(), s["end"], s["mid"], 3),
        TypeError,
        r"joints: expected a floating-point tensor, got dtype torch.int64",
        id="fit-integer-joints",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(edit(s["joints"], nan_at((0, 0))), s["end"], s["mid"], 3),
        ValueError,
        r"joints: expected finite values",
        id="fit-nan-joints",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], edit(s["end"], nan_at((3, 0, 3))), s["mid"], 3),
        ValueError,
        r"end_poses: expected finite values",
        id="fit-nan-frame",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(
            s["joints"],
            s["end"],
            edit(s["mid"], lambda T: T.__setitem__((0, 1, 3), float("inf"))),
            3,
        ),
        ValueError,
        r"mid_poses: expected finite values",
        id="fit-inf-frame",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], edit(s["end"], scale_rotation), s["mid"], 3),
        ValueError,
        r"end_poses: expected rotations .*in frame 0",
        id="fit-not-orthonormal",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], edit(s["mid"], mirror), 3),
        ValueError,
        r"mid_poses: expected rotations .*det R = -1 in frame 1",
        id="fit-reflection",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], edit(s["end"], bottom_row), s["mid"], 3),
        ValueError,
        r"end_poses: expected bottom rows \[0, 0, 0, 1\], got \[0.5, 0.0, 0.0, 1.0\] in frame 2",
        id="fit-bottom-row",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"][:-1], s["end"], s["mid"], 3),
        ValueError,
        r"end_poses: expected one frame per row of joints \(26\), got 27",
        id="fit-batch-mismatch",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"][:, :3], s["mid"], 3),
        ValueError,
        r"end_poses: expected shape \(27, 4, 4\), got \(27, 3, 4\)",
        id="fit-frame-shape",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"].float(), 3),
        ValueError,
        r"mid_poses: expected dtype torch.float64 on cpu \(as joints\), got dtype torch.float32",
        id="fit-mixed-dtypes",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"][:0], s["end"][:0], s["mid"][:0], 3),
        ValueError,
        r"joints: expected a non-empty tensor",
        id="fit-empty",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"], 0),
        ValueError,
        r"k: expected an int >= 1, got 0",
        id="fit-k-out-of-range",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"], 3.0),
        TypeError,
        r"k: expected an int, got float",
        id="fit-k-not-int",
    ),
    pytest.param(
        lambda s: ClassicIK.fit(s["joints"][:, 0], s["end"]),
        ValueError,
        r"joints: expected shape \(\*, \*\), got \(27,\)",
        id="fit-joint-vector-shape",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(
            s["joints"][:20], s["end"][:20], s["mid"][:20], 3, basis="fourier"
        ),
        ValueError,
        r"joints: robot A's basis fourier degree 1 \(27 functions\) needs at least 27 "
        r"movements, got 20",
        id="fit-too-few-movements",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"], 3, basis="fourier", degree=0),
        ValueError,
        r"degree: expected an int >= 1 or 3 of them, got 0",
        id="fit-degree",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"], 3, joint_types=["revolute"]),
        ValueError,
        r"joint_types: expected 6 of 'revolute' or 'prismatic'",
        id="fit-joint-types",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(
            s["joints"], s["end"], s["mid"], 3, ranges=torch.zeros(6, 3, dtype=F64)
        ),
        ValueError,
        r"ranges: expected shape \(6, 2\), got \(6, 3\)",
        id="fit-ranges-shape",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"], cuts=(3, 2)),
        ValueError,
        r"cuts: expected strictly increasing links in 1\.\.5 for 6 joints, got \(3, 2\)",
        id="fit-cuts",
    ),
    pytest.param(
        lambda s: s["model"].update(s["joints"], s["end"], s["mid"], forget=1.5),
        ValueError,
        r"forget: expected a number in \[0, 1\], got 1.5",
        id="update-forget",
    ),
    pytest.param(
        lambda s: s["model"].update(s["joints"], s["end"]),
        ValueError,
        r"mid_poses: a CompositeIK learns from F_I too",
        id="update-without-mid-poses",
    ),
    pytest.param(
        lambda s: s["model"].validate(s["joints"][:, :5], s["end"]),
        ValueError,
        r"joints: expected shape \(\*, 6\), got \(27, 5\)",
        id="validate-shape",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"], 3, position_weight=-1.0),
        ValueError,
        r"position_weight: expected a positive number, got -1.0",
        id="fit-position-weight",
    ),
    pytest.param(
        lambda s: CompositeIK.fit(s["joints"], s["end"], s["mid"], 3, startz=3),
        TypeError,
        r"unexpected setting\(s\) startz; the settings are position_weight, starts",
        id="fit-unknown-setting",
    ),
    pytest.param(
        lambda s: s["model"].solve(s["targets"][:, :3]),
        ValueError,
        r"targets: expected shape \(\.\.\., 4, 4\), got \(4, 3, 4\)",
        id="solve-shape",
    ),
    pytest.param(
        lambda s: s["model"].solve(s["targets"], initial=torch.zeros(4, 5, dtype=F64)),
        ValueError,
        r"initial: expected shape \(4, 6\), got \(4, 5\)",
        id="solve-initial-shape",
    ),
    pytest.param(
        lambda s: s["model"].solve(edit(s["targets"], nan_at((1, 2, 2)))),
        ValueError,
        r"targets: expected finite values",
        id="solve-nan",
    ),
    pytest.param(
        lambda s: s["model"].solve(s["targets"].long()),
        TypeError,
        r"targets: expected a floating-point tensor",
        id="solve-integer",
    ),
    pytest.param(
        lambda s: s["model"].solve(s["targets"][:0]),
        ValueError,
        r"targets: expected a non-empty tensor",
        id="solve-empty",
    ),
    pytest.param(
        lambda s: s["model"].solve(edit(s["targets"], scale_rotation)),
        ValueError,
        r"targets: expected rotations",
        id="solve-not-a-rotation",
    ),
    pytest.param(
        lambda s: s["model"].solve(edit(s["targets"], bottom_row)),
        ValueError,
        r"targets: expected bottom rows",
        id="solve-bottom-row",
    ),
    pytest.param(
        lambda s: s["model"].solve(s["targets"].float()),
        ValueError,
        r"targets: expected dtype torch.float64 on cpu \(as the model's buffers\)",
        id="solve-float32",
    ),
    pytest.param(
        lambda s: s["model"].solve(s["targets"].tolist()),
        TypeError,
        r"targets: expected a torch.Tensor, got list",
        id="solve-not-a-tensor",
    ),
    pytest.param(
        lambda s: CompositeIK(s["psom"], "psom"),
        TypeError,
        r"psoms\[1\]: expected a PSOM, got str",
        id="constructor-not-a-psom",
    ),
    pytest.param(
        lambda s: ClassicIK(PSOM([nodes(0.0, 1.0, 3)], torch.zeros(3, 4, dtype=F64))),
        ValueError,
        r"psom: expected reference vectors of 9 components \(a pose vector",
        id="constructor-wrong-components",
    ),
]


@pytest.mark.parametrize(("call", "error", "match"), CASES)
def test_bad_input_is_refused_with_a_clear_message(setup, call, error, match: str) -> None:
    with pytest.raises(error, match=match):
        call(setup)


def test_a_target_out_of_the_workspace_is_not_an_error(setup) -> None:
    far = setup["targets"].clone()
    far[:, :3, 3] *= 10  # metres away from any reachable point
    result = setup["model"].solve(far)
    assert not bool(result.converged.any())
    assert bool((result.residual > 1).all()) and bool(result.joints.isfinite().all())
