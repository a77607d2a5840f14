"""Saved models: bit-identical round trips, clear errors for bad files, atomic writes."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torch_psom import ClassicIK, CompositeIK
from torch_psom.experiments import draw_targets, learn
from torch_psom.io import VERSION as FILE_VERSION


@pytest.fixture(scope="module")
def model(puma) -> CompositeIK:
    return learn("composite", puma, 5, local=4, starts=3, position_weight=2.0)


@pytest.fixture(scope="module")
def targets(puma) -> torch.Tensor:
    return draw_targets(puma, 200, seed=21)[1]


def assert_same_solutions(a, b, targets: torch.Tensor) -> None:
    x, y = a.solve(targets), b.solve(targets)
    for name in ("joints", "converged", "residual", "iterations"):
        assert torch.equal(getattr(x, name), getattr(y, name)), name


def test_composite_round_trip_is_bit_identical(model, targets, tmp_path: Path) -> None:
    path = model.save(tmp_path / "arm.pt")
    loaded = CompositeIK.load(path)
    assert loaded.psom_a.local == 4 and loaded.starts == 3 and loaded.position_weight == 2.0
    assert_same_solutions(model, loaded, targets)


def test_classic_round_trip_is_bit_identical(puma, targets, tmp_path: Path) -> None:
    classic = learn("classic", puma, 3)
    loaded = ClassicIK.load(classic.save(tmp_path / "classic.pt"))
    assert_same_solutions(classic, loaded, targets)


def test_the_file_is_plain_tensors_and_numbers(model, tmp_path: Path) -> None:
    content = torch.load(model.save(tmp_path / "arm.pt"), weights_only=True)
    assert content["format"] == "torch-psom model" and content["version"] == FILE_VERSION
    assert content["kind"] == "CompositeIK" and len(content["body"]["psoms"]) == 2


def test_truncated_file_is_refused(model, tmp_path: Path) -> None:
    path = model.save(tmp_path / "arm.pt")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"not a readable torch-psom model file"):
        CompositeIK.load(path)


def test_corrupted_weights_are_refused(model, tmp_path: Path) -> None:
    path = model.save(tmp_path / "arm.pt")
    content = torch.load(path, weights_only=True)
    content["body"]["psoms"][1]["weights"][3, 2, 1, 0] += 1e-9  # one value changed, same checksum
    torch.save(content, path)
    with pytest.raises(ValueError, match=r"checksum does not match"):
        CompositeIK.load(path)


@pytest.mark.parametrize(
    ("write", "match"),
    [
        (lambda p: p.write_text("joints,x,y,z\n1,2,3,4\n"), r"not a readable torch-psom model"),
        (lambda p: torch.save({"weights": torch.zeros(3)}, p), r"torch file but not a torch-psom"),
        (lambda p: None, r"no model file"),
    ],
    ids=["text", "other-torch-file", "missing"],
)
def test_other_files_are_refused(write, match: str, tmp_path: Path) -> None:
    path = tmp_path / "arm.pt"
    write(path)
    with pytest.raises(ValueError, match=match):
        CompositeIK.load(path)


def test_newer_format_is_refused(model, tmp_path: Path) -> None:
    path = model.save(tmp_path / "arm.pt")
    content = torch.load(path, weights_only=True)
    content["version"] = FILE_VERSION + 1
    torch.save(content, path)
    with pytest.raises(ValueError, match=rf"format version {FILE_VERSION + 1}.*upgrade"):
        CompositeIK.load(path)


def test_another_kind_of_model_is_refused(model, tmp_path: Path) -> None:
    path = model.save(tmp_path / "arm.pt")
    with pytest.raises(ValueError, match=r"holds a 'CompositeIK', not a ClassicIK"):
        ClassicIK.load(path)


def test_a_crash_mid_save_keeps_the_previous_model(
    model, targets, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = model.save(tmp_path / "arm.pt")
    before = path.read_bytes()

    def crash(obj: object, f) -> None:
        f.write(b"half a model")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        model.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arm.pt"]  # no temporary left
    assert_same_solutions(model, CompositeIK.load(path), targets)


def test_load_onto_a_cuda_device(model, targets, tmp_path: Path, cuda: torch.device) -> None:
    loaded = CompositeIK.load(model.save(tmp_path / "arm.pt"), map_location=cuda)
    assert loaded.psom_a.weights.device.type == cuda.type
    result = loaded.solve(targets.to(cuda))
    torch.testing.assert_close(result.joints.cpu(), model.solve(targets).joints, rtol=0, atol=1e-9)


DATA = Path(__file__).resolve().parent / "data"


@pytest.mark.parametrize("version", [1, 2, 3])
def test_files_written_by_older_versions_load_and_compute_what_they_did(version: int) -> None:
    """Files saved by the releases of versions 1-3 themselves (tests/data/README.md): the
    models they hold compute the end frames their writers computed."""
    expected = torch.load(DATA / f"v{version}_expected.pt", weights_only=True)
    for cls, name in ((CompositeIK, "composite"), (ClassicIK, "classic")):
        path = DATA / f"v{version}_{name}.pt"
        assert torch.load(path, weights_only=True)["version"] == version
        model = cls.load(path)
        frames = model.forward_frames(expected["joints"])
        torch.testing.assert_close(frames, expected[name], rtol=0, atol=1e-12)
    assert CompositeIK.load(DATA / f"v{version}_composite.pt").psom_a.local == 4


def test_a_corrupted_version_1_file_is_refused(tmp_path: Path) -> None:
    content = torch.load(DATA / "v1_composite.pt", weights_only=True)
    content["psoms"][0]["weights"][0, 0, 0, 0] += 1e-9  # one value changed, same checksum
    torch.save(content, tmp_path / "old.pt")
    with pytest.raises(ValueError, match=r"checksum does not match"):
        CompositeIK.load(tmp_path / "old.pt")
