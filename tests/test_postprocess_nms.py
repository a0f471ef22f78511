"""Circle NMS of the post-processing (``postprocess.nms_radius_m``) and the postprocess options."""

from __future__ import annotations

import math

import pytest
import torch

from pipkit.errors import ConfigError
from pipkit.models.output import PIPOutput
from pipkit.models.postprocess import circle_nms_keep, postprocess, postprocess_options


def nms_case() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Five boxes of one sample: car A at (0, 0) score 0.9, car B 1.5 m away 0.8, car C 1.5 m beyond B
    (3 m from A) 0.7, pedestrian D on A's centre 0.6, car E 10 m away 0.5."""
    xy = torch.tensor([[[0.0, 0.0], [1.5, 0.0], [3.0, 0.0], [0.0, 0.0], [10.0, 0.0]]])
    scores = torch.tensor([[0.9, 0.8, 0.7, 0.6, 0.5]])
    labels = torch.tensor([[0, 0, 0, 8, 0]])
    return xy, scores, labels


@pytest.mark.parametrize(
    ("radius_m", "kept"),
    [
        (1.0, [True, True, True, True, True]),  # nothing nearer than 1 m within a class
        (2.0, [True, False, False, True, True]),  # B by A; C by B, though B itself is dropped (fast NMS)
        (3.0, [True, False, False, True, True]),  # C lies exactly 3 m from A: B, not A, drops it
        (3.5, [True, False, False, True, True]),
        (11.0, [True, False, False, True, False]),  # E too; the pedestrian keeps its own class
    ],
    ids=["r1", "r2", "r3-strict", "r3.5", "r11"],
)
def test_circle_nms_drops_lower_scored_boxes_of_a_class_within_the_radius(radius_m: float, kept: list[bool]) -> None:
    xy, scores, labels = nms_case()
    assert circle_nms_keep(xy, scores, labels, radius_m).tolist() == [kept]


def test_circle_nms_does_not_depend_on_the_query_order() -> None:
    """The same boxes in reversed query order keep the same boxes (ranking is by score)."""
    xy, scores, labels = nms_case()
    rev = circle_nms_keep(xy.flip(1), scores.flip(1), labels.flip(1), 2.0)
    assert rev.flip(1).tolist() == [[True, False, False, True, True]]


def test_postprocess_with_nms_returns_only_the_kept_agents_by_score() -> None:
    """Through postprocess: with nms_radius_m=2 the sample keeps A, D, E (query indices 0, 3, 4) in score order
    and their trajectories; without NMS all five."""
    xy, scores, labels = nms_case()
    logits = torch.full((1, 1, 5, 10), -30.0)
    logits[0, 0, torch.arange(5), labels[0]] = torch.logit(scores[0])
    boxes = torch.zeros(1, 1, 5, 10)
    boxes[..., :2], boxes[..., 3:6], boxes[..., 7] = xy, torch.tensor([2.0, 4.0, 1.5]), 1.0
    out = PIPOutput(det_logits=logits, det_boxes=boxes, traj=torch.zeros(1, 5, 2, 3, 2),
                    mode_logits=torch.zeros(1, 5, 2))
    pred = postprocess(out, [{}], max_agents=5, nms_radius_m=2.0)[0]
    assert pred.query_index.tolist() == [0, 3, 4]
    assert pred.scores.tolist() == pytest.approx([0.9, 0.6, 0.5])
    assert pred.labels.tolist() == [0, 8, 0] and pred.boxes.shape == (3, 9) and pred.trajs.shape == (3, 2, 3, 2)
    torch.testing.assert_close(pred.trajs[:, :, 0], xy[0, [0, 3, 4]][:, None].expand(3, 2, 2))  # paths start there
    assert postprocess(out, [{}], max_agents=5)[0].query_index.tolist() == [0, 1, 2, 3, 4]
    assert postprocess(out, [{}], max_agents=2, nms_radius_m=2.0)[0].query_index.tolist() == [0, 3]
    # across classes the pedestrian on the car's centre goes too
    assert postprocess(out, [{}], max_agents=5, nms_radius_m=2.0, nms_class_agnostic=True)[0].query_index.tolist() == [0, 4]


def test_postprocess_options_merge_defaults_options_and_non_null_overrides() -> None:
    assert postprocess_options(None) == {"max_agents": 100, "max_map_elements": 50, "nms_radius_m": 0.0,
                                         "nms_class_agnostic": False, "heading_from_velocity_mps": None}
    got = postprocess_options({"max_agents": 30, "nms_radius_m": 2}, {"nms_radius_m": None, "max_map_elements": 7})
    assert got == {"max_agents": 30, "max_map_elements": 7, "nms_radius_m": 2.0, "nms_class_agnostic": False,
                   "heading_from_velocity_mps": None}
    assert postprocess_options({"nms_radius_m": 2.0}, {"nms_radius_m": 0})["nms_radius_m"] == 0.0


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        ({"nms_radius_m": -1.0}, "postprocess.nms_radius_m must be a distance >= 0 (m; 0 = off), got -1.0"),
        ({"nms_radius_m": math.inf}, "postprocess.nms_radius_m must be a distance >= 0 (m; 0 = off), got inf"),
        ({"nms_radius_m": "2m"}, "postprocess.nms_radius_m must be a distance >= 0 (m; 0 = off), got '2m'"),
        ({"max_agents": 0}, "postprocess.max_agents must be an integer >= 1, got 0"),
        ({"nms_class_agnostic": "yes"}, "postprocess.nms_class_agnostic must be true or false, got 'yes'"),
        ({"heading_from_velocity_mps": -2.0},
         "postprocess.heading_from_velocity_mps must be in (0, inf), got -2.0"),
        ({"nms": 2.0}, "postprocess has unknown options ['nms']; known: max_agents, max_map_elements, nms_radius_m, "
                       "nms_class_agnostic, heading_from_velocity_mps"),
    ],
    ids=["negative", "inf", "string", "zero-agents", "not-a-bool", "negative-heading-speed", "unknown-key"],
)
def test_bad_postprocess_options_are_one_line_config_errors(options: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        postprocess_options(options)
    assert str(err.value) == needle
