"""init_from: a run starts from another run's model weights, part by part, or fails in one line."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from pipkit.errors import PipkitError
from pipkit.training.warm_start import warm_start


class Tiny(nn.Module):
    """Three parts, as PIP has backbone / det_head / traj_decoder, one of them with a norm buffer."""

    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Linear(3, width), nn.BatchNorm1d(width))
        self.det_head = nn.Linear(width, 2)
        self.traj_decoder = nn.Linear(width, 5)


def save_run(model: nn.Module, path: Path) -> Path:
    """A checkpoint laid out as Lightning saves a PIPModule: the model's tensors under ``model.``."""
    torch.save({"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}, "global_step": 7}, path)
    return path


def filled(value: float, width: int = 4) -> Tiny:
    model = Tiny(width)
    with torch.no_grad():
        for tensor in model.state_dict().values():
            if tensor.is_floating_point():
                tensor.fill_(value)
    return model


def same(a: nn.Module, b: nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


def test_named_parts_are_copied_and_the_rest_stays(tmp_path: Path) -> None:
    """init_modules=[backbone, det_head]: those equal the source (buffers too), traj_decoder keeps its own."""
    source = filled(1.5)
    ckpt = save_run(source, tmp_path / "stage1.ckpt")
    target = filled(-2.0)
    report = warm_start(target, str(ckpt), ["backbone", "det_head"])
    assert same(target.backbone, source.backbone) and same(target.det_head, source.det_head)
    assert torch.all(target.traj_decoder.weight == -2.0)
    # Linear (2) + BatchNorm (weight, bias, running mean / var, batch count: 5)
    assert report.loaded == {"backbone": 7, "det_head": 2} and report.fresh == ("traj_decoder",)
    assert "loaded backbone (7 tensors), det_head (2 tensors); initialized afresh: traj_decoder" in report.summary("x")


def test_by_default_every_part_the_checkpoint_has(tmp_path: Path) -> None:
    """A perception-only checkpoint (no traj_decoder weights) loads its parts; the decoder stays fresh."""
    source = filled(0.5)
    weights = {f"model.{k}": v for k, v in source.state_dict().items() if not k.startswith("traj_decoder")}
    torch.save({"state_dict": weights}, tmp_path / "perception.ckpt")
    target = filled(3.0)
    report = warm_start(target, str(tmp_path / "perception.ckpt"))
    assert set(report.loaded) == {"backbone", "det_head"} and report.fresh == ("traj_decoder",)
    assert same(target.det_head, source.det_head) and torch.all(target.traj_decoder.bias == 3.0)


def test_checkpoint_tensors_the_model_lacks_are_counted(tmp_path: Path) -> None:
    """A det head saved with one more tensor (another config of it) loads what fits and says so."""
    source = filled(1.0)
    weights = {f"model.{k}": v for k, v in source.state_dict().items()}
    weights["model.det_head.extra_branch.weight"] = torch.ones(2, 2)
    torch.save({"state_dict": weights}, tmp_path / "more.ckpt")
    target = filled(0.0)
    report = warm_start(target, str(tmp_path / "more.ckpt"), ["det_head"])
    assert report.loaded == {"det_head": 2} and report.ignored == 1 and same(target.det_head, source.det_head)
    assert report.summary("x").endswith("; 1 checkpoint tensors of those parts unused")


@pytest.mark.parametrize(
    ("modules", "needle"),
    [
        pytest.param(["backbone", "map_head"], "init_modules: 'map_head' is not a part of this model", id="unknown-part"),
        pytest.param(["traj_decoder"], "init_modules: 'traj_decoder' is not in init_from=", id="part-not-in-ckpt"),
    ],
)
def test_a_part_that_is_not_there_is_named(tmp_path: Path, modules: list[str], needle: str) -> None:
    source = filled(1.0)
    weights = {f"model.{k}": v for k, v in source.state_dict().items() if not k.startswith("traj_decoder")}
    torch.save({"state_dict": weights}, tmp_path / "p.ckpt")
    target = filled(0.0)
    with pytest.raises(PipkitError, match=needle.replace("(", r"\(")):
        warm_start(target, str(tmp_path / "p.ckpt"), modules)
    assert torch.all(target.backbone[0].weight == 0.0)


def test_a_shape_mismatch_names_the_tensor_and_copies_nothing(tmp_path: Path) -> None:
    """det_head with another number of outputs: the error names it, and the backbone, which was
    checked first and fits, is not copied either."""
    weights = {f"model.{k}": v for k, v in filled(1.0).state_dict().items()}
    weights["model.det_head.weight"] = torch.ones(3, 4)
    torch.save({"state_dict": weights}, tmp_path / "other.ckpt")
    target = filled(0.0)
    with pytest.raises(PipkitError, match=r"det_head\.weight has shape \(3, 4\) in the checkpoint, \(2, 4\) in this model"):
        warm_start(target, str(tmp_path / "other.ckpt"), ["backbone", "det_head"])
    assert torch.all(target.backbone[0].weight == 0.0) and torch.all(target.det_head.weight == 0.0)


def test_a_missing_tensor_of_a_part_is_named(tmp_path: Path) -> None:
    source = filled(1.0)
    weights = {f"model.{k}": v for k, v in source.state_dict().items() if k != "det_head.bias"}
    torch.save({"state_dict": weights}, tmp_path / "cut.ckpt")
    with pytest.raises(PipkitError, match=r"the checkpoint lacks det_head\.bias"):
        warm_start(filled(0.0), str(tmp_path / "cut.ckpt"), ["det_head"])


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        pytest.param(None, "no such checkpoint file", id="missing"),
        pytest.param(b"not a checkpoint", "not a pipkit checkpoint", id="garbage"),
        pytest.param({"weights": 1}, "not a pipkit checkpoint (KeyError", id="no-state-dict"),
        pytest.param({"state_dict": {"encoder.w": torch.zeros(1)}}, "no model.* weights", id="foreign-model"),
    ],
)
def test_a_file_that_is_not_a_run_is_one_error(tmp_path: Path, content, needle: str) -> None:
    path = tmp_path / "x.ckpt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        torch.save(content, path)
    with pytest.raises(PipkitError) as info:
        warm_start(filled(0.0), str(path))
    message = str(info.value)
    assert message.startswith(f"init_from={path}: ") and needle in message and "\n" not in message
