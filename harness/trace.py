"""Per-macro-step traces of closed-loop episodes (`harness eval --trace DIR`), to see why a
learned policy fails before guessing: at every macro step the live TCP pose, the keypose
and gripper the policy predicted, the nearest keypose of any demo, and, when the episode is
one a demo recorded (a training seed), how far the live observation is from the recorded
one at the same macro step (TCP pose, mean image and depth difference) and what the policy
predicts from the recorded observation instead: a policy that is right on the recording
and wrong on the live scene is sensitive to the shift closed loop brings, not untrained.

One JSON line per macro step in DIR/<task>_<method>_v<variation>_s<seed>.jsonl.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from harness.control import rotation_angle_deg

_EPISODE = re.compile(r"_v(\d+)_s(\d+)(?:\.mcap)?$")


def pose_gap(a, b) -> dict:
    """Position (cm) and rotation (degrees) between two poses (xyz + wxyz ...)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return {"cm": round(float(np.linalg.norm(a[:3] - b[:3])) * 100, 3), "deg": round(float(rotation_angle_deg(a[3:7], b[3:7])), 3)}


class DemoIndex:
    """The keyframe samples of demo folders: every demo keypose, and the samples of each
    recorded episode in macro-step order."""

    def __init__(self, folders: list[str]):
        import chained_policy as cp

        self.samples, self.episodes = [], {}
        for folder in folders:
            for s in cp.read_dataset(str(folder)):
                if s["view"] is not None:
                    continue  # a keyframe view (a perturbed state), not what the demo recorded
                m = _EPISODE.search(Path(s["episode"]).name)
                self.samples.append(s)
                if m:
                    self.episodes.setdefault((int(m.group(1)), int(m.group(2))), []).append(s)
        if not self.samples:
            raise ValueError(f"--trace-demos {folders}: no demo samples found")
        for v in self.episodes.values():
            v.sort(key=lambda s: s["start"])
        self.keyposes = np.stack([s["keypose"] for s in self.samples])

    def nearest(self, keypose) -> dict:
        """The demo keypose nearest in position to `keypose`, with its gap."""
        d = np.linalg.norm(self.keyposes[:, :3] - np.asarray(keypose)[:3], axis=1)
        i = int(np.argmin(d))
        s = self.samples[i]
        return {"episode": Path(s["episode"]).name, "start": int(s["start"]), **pose_gap(keypose, s["keypose"]),
                "gripper": round(float(s["keypose"][7]), 3)}

    def recorded(self, variation: int, seed: int, macro_step: int):
        """The demo sample of this episode at this macro step, if a demo recorded it."""
        samples = self.episodes.get((variation, seed), [])
        return samples[macro_step] if macro_step < len(samples) else None


def observation_gap(live: dict, recorded: dict, cameras: list[str]) -> dict:
    """How far a live observation (rig arrays) is from a recorded sample's, over the
    policy's cameras: TCP pose, mean |image difference| (0-255) and mean |depth difference| (m)."""
    li = [live["cameras"].index(c) for c in cameras]
    ri = [recorded["cameras"].index(c) for c in cameras]
    img = np.abs(live["images"][li].astype(np.int16) - recorded["images"][ri].astype(np.int16)).mean()
    dep = np.abs(live["depth"][li].astype(np.float32) - recorded["depth"][ri]).mean()
    return {"tcp": pose_gap(live["proprio"], recorded["proprio"]), "image_mean_abs": round(float(img), 2),
            "depth_mean_abs_m": round(float(dep), 4), "gripper": round(float(live["proprio"][7] - recorded["proprio"][7]), 3)}


class Tracer:
    """Wraps a policy (same interface): every act() call adds one trace line."""

    def __init__(self, policy, demos: DemoIndex | None):
        self.policy, self.demos = policy, demos
        self.method, self.checkpoint_hash = policy.method, policy.checkpoint_hash
        self.cameras = getattr(policy, "cameras", None)
        self.lines: list[dict] = []

    def reset(self, env, key) -> None:
        self.key, self.lines = key, []
        self.policy.reset(env, key)

    def act(self, observation: dict):
        action = self.policy.act(observation)
        k = np.asarray(action.keypose, float)
        line = {"macro_step": int(observation["macro_step"]), "tcp": np.round(observation["proprio"], 5).tolist(),
                "keypose": np.round(k, 5).tolist(), "gripper": round(float(k[7]), 3),
                "move": pose_gap(observation["proprio"], k), "segment": action.segment is not None,
                "policy_s": round(float(action.policy_s), 4)}
        if action.ghosts:
            # each ghost stage's best three points and probabilities
            line["ghosts"] = [[{"xyz": np.round(p, 4).tolist(), "p": round(float(q), 4)}
                               for p, q in zip(g["positions"][:3], g["probabilities"][:3])] for g in action.ghosts]
        if self.demos is not None:
            line["nearest_demo_keypose"] = self.demos.nearest(k)
            rec = self.demos.recorded(self.key.variation, self.key.seed, line["macro_step"])
            if rec is not None:
                line["recorded"] = {"keypose": np.round(rec["keypose"], 5).tolist(),
                                    "predicted_vs_recorded_keypose": pose_gap(k, rec["keypose"]),
                                    "observation_gap": observation_gap(observation, rec, list(self.cameras or rec["cameras"]))}
                if hasattr(self.policy, "act_recorded"):
                    kr = np.asarray(self.policy.act_recorded(rec), float)
                    line["recorded"]["prediction_on_recorded_observation"] = {
                        "keypose": np.round(kr, 5).tolist(), "vs_recorded_keypose": pose_gap(kr, rec["keypose"]),
                        "vs_live_prediction": pose_gap(kr, k)}
        self.lines.append(line)
        return action

    def write(self, out_dir: Path, result) -> Path:
        out_dir.mkdir(parents=True, exist_ok=True)
        key = self.key
        path = out_dir / f"{key.task}_{self.method}_v{key.variation}_s{key.seed}.jsonl"
        end = {"episode_end": True, "success": bool(result.success_once), "failure_reason": result.failure_reason,
               "macro_steps": result.macro_steps, "control_steps": result.control_steps}
        path.write_text("".join(json.dumps(line) + "\n" for line in [*self.lines, end]))
        return path


def describe(lines: list[dict]) -> str:
    """A few readable lines per macro step (what `harness eval --trace` prints)."""
    out = []
    for ln in lines:
        if ln.get("episode_end"):
            out.append(f"  end: success={ln['success']} ({ln['failure_reason'] or 'solved'}), {ln['macro_steps']} macro steps")
            continue
        text = (f"  macro {ln['macro_step']}: keypose {np.round(ln['keypose'][:3], 3).tolist()} gripper {ln['gripper']:.2f}, "
                f"move {ln['move']['cm']:.1f} cm / {ln['move']['deg']:.1f} deg")
        if "nearest_demo_keypose" in ln:
            n = ln["nearest_demo_keypose"]
            text += f"; nearest demo keypose {n['cm']:.1f} cm / {n['deg']:.1f} deg away"
        if "recorded" in ln:
            r = ln["recorded"]
            g = r["observation_gap"]
            text += (f"; vs recorded keypose {r['predicted_vs_recorded_keypose']['cm']:.1f} cm; live obs off the recording by "
                     f"{g['tcp']['cm']:.2f} cm / {g['tcp']['deg']:.1f} deg, image {g['image_mean_abs']:.1f}/255, depth {g['depth_mean_abs_m']:.3f} m")
            if "prediction_on_recorded_observation" in r:
                p = r["prediction_on_recorded_observation"]
                text += f"; from the recorded obs it predicts {p['vs_recorded_keypose']['cm']:.1f} cm off"
        out.append(text)
    return "\n".join(out)
