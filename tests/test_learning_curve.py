"""scripts/learning_curve.py: `--recipe` trains a curve with the config overrides a sweep spec's
sweep gives the same task and method, so the two cannot drift apart; the checkpoint rule and
its tie-breaks."""

import importlib.util
import json
from pathlib import Path

import pytest

from harness.sweep_plan import Spec
from harness.training import apply_override

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("learning_curve", ROOT / "scripts" / "learning_curve.py")
learning_curve = importlib.util.module_from_spec(spec)
spec.loader.exec_module(learning_curve)


def _config():
    return {"ghost": {"language_layers": 0}, "diffuser": {"prediction_type": "epsilon", "blend_ends": False, "position_frame": "workspace"},
            "training": {"denoiser_only": False, "keypose_noise": [0.0, 0.0], "start_noise": [0.0, 0.0],
                         "augment": {"crop_scale": None, "proprio_position_std": 0.0, "proprio_rotation_std_deg": 0.0}}}


@pytest.mark.parametrize("task,method", [("pick_and_lift", "chained_diffuser"), ("put_cup_in_cabinet", "act3d_planner"),
                                         ("wipe_desk", "act3d_regression")])
def test_the_recipe_gives_the_config_the_lead_sweep_trains(task, method):
    lead = ROOT / "benchmarks" / "lead.toml"
    items = learning_curve.recipe_overrides(str(lead), task, method)
    expected = Spec.load(lead).overrides_for(task, method)
    assert items and len(items) == len(expected)
    from_curve, from_sweep = _config(), _config()
    for item in items:  # what the curve passes to harness train --set
        apply_override(from_curve, item)
    for key, value in expected.items():  # what the sweep applies (harness/sweep.py)
        apply_override(from_sweep, f"{key}={json.dumps(value)}")
    assert from_curve == from_sweep != _config()
    if task == "pick_and_lift":
        assert from_curve["ghost"]["language_layers"] == 2  # the task's own override is in


def test_no_recipe_adds_nothing_and_a_missing_spec_is_a_clear_error(tmp_path):
    assert learning_curve.recipe_overrides(None, "push_button", "act3d_planner") == []
    with pytest.raises(SystemExit, match="--recipe .*nope.toml"):
        learning_curve.recipe_overrides(str(tmp_path / "nope.toml"), "push_button", "act3d_planner")


def test_the_checkpoint_rule_breaks_ties_on_keyposes_then_segments_then_the_earliest():
    rule = learning_curve.checkpoint_rule
    assert rule([]) is None
    rows = [{"steps": 1000, "successes": 3}, {"steps": 2000, "successes": 5}, {"steps": 3000, "successes": 5}]
    assert rule(rows) == 2000  # most successes, then the earliest
    rows[2]["valid_pos_cm_median"], rows[1]["valid_pos_cm_median"] = 1.0, 2.0
    assert rule(rows) == 3000  # the lower keypose error
    # a denoiser under a frozen head: equal keypose errors, so its segments decide
    frozen = [{"steps": n, "successes": 0, "valid_pos_cm_median": 1.022, "valid_segment_to_own_demo_cm_mean": d}
              for n, d in ((6000, 5.6), (12000, 5.2), (24000, 4.1))]
    assert rule(frozen) == 24000
    frozen[2]["successes"] = 0
    frozen[0]["successes"] = 1
    assert rule(frozen) == 6000  # successes first
