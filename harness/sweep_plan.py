"""What a sweep runs: its spec (benchmark or ablation, TOML, checked on load) and the plan,
the grid of demo, training and evaluation jobs (tasks x methods x training seeds x camera
settings) with their dependencies. harness/sweep.py runs the plan.

The spec is TOML:

    name = "smoke"
    preset = "smoke"                 # policy preset: smoke | cpu | paper
    tasks = ["close_door"]
    methods = ["expert", "act3d_planner", "chained_diffuser"]
    train_seeds = [0]
    episodes = 2                     # evaluation episodes per (task, method, seed, camera)
    cameras = ["default", "perturbed"]
    demos = 2                        # demos per task (recorded when missing)
    out = "runs/sweep/smoke"         # demos/, checkpoints/, results.sqlite, sweep.log
    workers = 2
    steps = { act3d_planner = 20 }   # optional: training steps per method
    task_steps = { close_door = { act3d_planner = 40 } }  # optional: a task's own steps for some methods
    demo_perturbation = { posture_std = 0.3, position_std = 0.02, rotation_std_deg = 5.0 }
                                     # optional: DART-style demos (tasks.expert.Perturbation)
    demo_keyframe_views = { count = 3 }  # optional: perturbed keypose samples (harness.demos.KeyframeViews)
    train_overrides = { "training.rotation_weight" = 10 }  # optional: config overrides for every training job

    [method_overrides.chained_diffuser]  # optional: overrides for one method's training jobs (after train_overrides)
    "training.denoiser_only" = true

    [task_overrides.close_door.act3d_planner]  # optional: overrides for one method on one task (applied last)
    "ghost.language_layers" = 2

`extends = "benchmarks/lead.toml"` takes another benchmark spec's keys, and the file's own
replace them (each whole: a table given is the whole table); the base's tables keyed by
task or method (steps, method_overrides, task_steps, task_overrides) keep only this spec's
tasks and methods.

`multi_task = true` trains one model per (method, training seed) on the demos of all the
spec's tasks together, conditioned on each demo's instruction (as the paper's real-world
model), and evaluates it on each task; its checkpoints are in out/checkpoints/multi_task/.
A multi-task spec has no task_steps or task_overrides: one model has one config.

An ablation spec (it has a `factor`) varies one setting of one method on some tasks of a
benchmark spec (`base`), reusing that benchmark's demos and trained checkpoints:

    name = "ghost_points"
    base = "benchmarks/cpu.toml"
    tasks = ["open_fridge"]
    method = "chained_diffuser"
    factor = "ghost.inference_points"   # an inference setting: the same checkpoint, evaluated per value
    values = [[1000, 500, 500], [4000, 2000, 2000]]
    default = [4000, 2000, 2000]        # the base's value: every other arm is paired with it
    episodes = 10
    out = "runs/ablations/ghost_points"

Any other factor is a training setting (a config key, e.g. "diffuser.segment_length"): each
value other than the default trains its own checkpoint (from the base's keypose head where
the method has one). Each arm's rows are stored under the method label
"METHOD FACTOR=VALUE", so the report pairs arms on the same episodes like methods.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

from harness.methods import LEARNED_METHODS, METHOD_ORDER, PRESETS
from harness.results import arm_label

CAMERAS = ("default", "perturbed")


def _read_toml(path: str | Path) -> dict:
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path}: cannot read the sweep spec ({e})") from e


def _with_extends(path: str | Path, raw: dict, seen: tuple = ()) -> dict:
    """A benchmark spec's keys over those of the spec it `extends` (a path, as `base` is):
    each key given replaces the base's whole value; the base's tables keyed by task or
    method keep only the spec's tasks and methods."""
    if "extends" not in raw:
        return raw
    base_path = raw["extends"]
    seen = seen + (Path(path).resolve(),)
    if not isinstance(base_path, str) or Path(base_path).resolve() in seen:
        raise ValueError(f"{path}: extends: expected the path of another benchmark spec (not one that extends it back)")
    base = _read_toml(base_path)
    if "factor" in base:
        raise ValueError(f"{path}: extends {base_path}, an ablation spec; a benchmark spec extends a benchmark spec")
    merged = {**_with_extends(base_path, base, seen), **{k: v for k, v in raw.items() if k != "extends"}}
    tasks, methods = merged.get("tasks", []), merged.get("methods", [])

    def keep(table, names):
        return {k: v for k, v in table.items() if k in names} if isinstance(table, dict) else table

    for key in ("steps", "method_overrides"):
        if key not in raw and key in merged:
            merged[key] = keep(merged[key], methods)
    for key in ("task_steps", "task_overrides"):
        if key not in raw and isinstance(merged.get(key), dict):
            merged[key] = {t: keep(v, methods) for t, v in keep(merged[key], tasks).items()}
            merged[key] = {t: v for t, v in merged[key].items() if v}
    return merged


def _read_spec(path: str | Path, cls, raw: dict | None = None) -> dict:
    """A spec file's TOML (or `raw`, read from it), with its keys checked against the
    fields of `cls`."""
    raw = _read_toml(path) if raw is None else raw
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(raw) - fields
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}; a spec has {sorted(fields)}")
    required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    missing = required - set(raw)
    if missing:
        raise ValueError(f"{path}: missing keys {sorted(missing)}")
    return raw


@dataclasses.dataclass
class Spec:
    name: str
    preset: str
    tasks: list[str]
    methods: list[str]
    train_seeds: list[int]
    episodes: int
    cameras: list[str]
    demos: int
    out: str
    workers: int = 1
    steps: dict = dataclasses.field(default_factory=dict)
    # a task's own training steps for some methods, over `steps`: { TASK = { METHOD = N } }
    task_steps: dict = dataclasses.field(default_factory=dict)
    seed_start: int | None = None
    # macro steps per evaluation episode (default: the task's budget); the smoke preset
    # caps it so a pipeline check stays short
    macro_budget: int | None = None
    # camera perturbation only where the paper measures it (Table 4: group A)
    perturb_groups: list = dataclasses.field(default_factory=lambda: ["A", "B"])
    # DART-style noise in the recorded demos: tasks.expert.Perturbation's settings ({}: plain demos)
    demo_perturbation: dict = dataclasses.field(default_factory=dict)
    # perturbed keypose samples at the demos' free keyframes: harness.demos.KeyframeViews' settings ({}: none)
    demo_keyframe_views: dict = dataclasses.field(default_factory=dict)
    # config overrides for every training job, e.g. { "training.rotation_weight" = 10 }
    train_overrides: dict = dataclasses.field(default_factory=dict)
    # config overrides for one method's training jobs, applied after train_overrides,
    # e.g. { chained_diffuser = { "training.denoiser_only" = true } }
    method_overrides: dict = dataclasses.field(default_factory=dict)
    # config overrides for one method's training jobs on one task, applied last,
    # e.g. { pick_and_lift = { act3d_planner = { "ghost.language_layers" = 2 } } }
    task_overrides: dict = dataclasses.field(default_factory=dict)
    # one model per (method, training seed) for all the tasks (MULTI_TASK), instead of one per task
    multi_task: bool = False

    def model_of(self, task: str) -> str:
        """Whose model evaluates `task`: the task's own, or the spec's one multi-task model."""
        return MULTI_TASK if self.multi_task else task

    def steps_for(self, task: str, method: str) -> int | None:
        """Training steps of `method` on `task`: the task's own, else the method's, else the
        preset's (None)."""
        return self.task_steps.get(task, {}).get(method, self.steps.get(method))

    def overrides_for(self, task: str, method: str) -> dict:
        """The config overrides of `method`'s training jobs on `task`: train_overrides, then
        the method's own, then the task's for that method."""
        return {**self.train_overrides, **self.method_overrides.get(method, {}),
                **self.task_overrides.get(task, {}).get(method, {})}

    @staticmethod
    def load(path: str | Path) -> "Spec":
        from tasks import registry

        spec = Spec(**_read_spec(path, Spec, _with_extends(path, _read_toml(path))))
        if spec.preset not in PRESETS:
            raise ValueError(f"{path}: preset {spec.preset!r}; presets: {', '.join(PRESETS)}")
        for t in spec.tasks:
            if t not in registry.TASKS:
                raise ValueError(f"{path}: unknown task {t!r}; the suite has {', '.join(sorted(registry.TASKS))}")
        for m in spec.methods:
            if m not in METHOD_ORDER:
                raise ValueError(f"{path}: unknown method {m!r}; methods: {', '.join(METHOD_ORDER)}")
        for c in spec.cameras:
            if c not in CAMERAS:
                raise ValueError(f"{path}: unknown camera setting {c!r}; use {', '.join(CAMERAS)}")
        if spec.episodes <= 0 or spec.demos < 0 or spec.workers <= 0:
            raise ValueError(f"{path}: episodes and workers must be positive, demos >= 0")
        import chained_policy as cp

        from harness.training import apply_override
        from tasks.expert import Perturbation

        learned = [m for m in spec.methods if m != "expert"]
        if not isinstance(spec.multi_task, bool):
            raise ValueError(f"{path}: multi_task: expected true or false")
        if spec.multi_task and (spec.task_steps or spec.task_overrides):
            raise ValueError(f"{path}: a multi_task spec trains one model for all its tasks, so it has no task_steps or "
                             "task_overrides; set steps / method_overrides for every task at once")
        for task, steps in spec.task_steps.items():
            if task not in spec.tasks or not isinstance(steps, dict) or any(
                    m not in learned or not isinstance(n, int) or isinstance(n, bool) or n <= 0 for m, n in steps.items()):
                raise ValueError(f"{path}: task_steps.{task}: expected a table of positive training steps per learned method "
                                 f"({', '.join(learned)}) for one of the spec's tasks")
        for method, overrides in spec.method_overrides.items():
            if method not in learned or not isinstance(overrides, dict):
                raise ValueError(f"{path}: method_overrides.{method}: expected a table of config overrides for one of "
                                 f"the spec's learned methods ({', '.join(learned)})")
        for task, methods in spec.task_overrides.items():
            if task not in spec.tasks or not isinstance(methods, dict) or any(
                    m not in learned or not isinstance(o, dict) for m, o in methods.items()):
                raise ValueError(f"{path}: task_overrides.{task}: expected a table of config overrides per learned method "
                                 f"({', '.join(learned)}) for one of the spec's tasks")
        for task in spec.tasks:
            configs = {}
            for method in learned:
                cfg = cp.default_config(spec.preset, method)
                try:
                    for key, value in spec.overrides_for(task, method).items():
                        apply_override(cfg, f"{key}={json.dumps(value)}")
                    configs[method] = cp.validate_config(cfg)
                except ValueError as e:
                    raise ValueError(f"{path}: train_overrides / method_overrides / task_overrides for {method} on {task}: {e}") from None
            for method in HEAD_METHODS:
                if method in configs and "act3d_planner" in configs:  # trained from its head (plan)
                    key = cp.keypose_architecture_difference(configs["act3d_planner"], configs[method])
                    if key is not None:
                        raise ValueError(f"{path}: on {task}, {method} is trained from act3d_planner's keypose head, but "
                                         f"their configs differ in {key}; give both the same {key} (method_overrides / "
                                         "task_overrides)")
        try:
            Perturbation(**spec.demo_perturbation)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: demo_perturbation: {e}; keys: {', '.join(Perturbation.SETTINGS)}") from None
        from harness.demos import KeyframeViews

        try:
            KeyframeViews(**spec.demo_keyframe_views)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: demo_keyframe_views: {e}; keys: {', '.join(KeyframeViews.SETTINGS)}") from None
        return spec


@dataclasses.dataclass
class Job:
    kind: str  # demos | train | eval
    name: str
    args: dict
    after: list[str]


HEAD_METHODS = ("chained_diffuser", "act3d_regression")  # trained from the act3d_planner keypose head
# the name a multi-task spec's models go by in checkpoint folders and job names (no task has it)
MULTI_TASK = "multi_task"


def checkpoint_dir(out: str | Path, model: str, method: str, seed: int) -> str:
    """Where a training job writes: `model` is a task, or MULTI_TASK."""
    return str(Path(out) / "checkpoints" / model / method / f"seed{seed}")


def train_job_name(model: str, method: str, seed: int) -> str:
    return f"train {model} {method} seed{seed}"


def _train_jobs(spec: Spec, model: str, tasks: list[str], learned: list[str], out: Path) -> list[Job]:
    """The training jobs of one model (a task's, or MULTI_TASK's on all the tasks' demos)."""
    jobs = []
    demos = [str(out / "demos" / t) for t in tasks]
    for seed in spec.train_seeds:
        for method in learned:
            after = [f"demos {t}" for t in tasks]
            init_from = None
            if method in HEAD_METHODS and "act3d_planner" in learned:
                # reuse the trained keypose head instead of retraining it
                init_from = checkpoint_dir(out, model, "act3d_planner", seed)
                after.append(train_job_name(model, "act3d_planner", seed))
            jobs.append(Job("train", train_job_name(model, method, seed),
                            {"task": model, "method": method, "preset": spec.preset, "seed": seed, "demos": demos,
                             "out": checkpoint_dir(out, model, method, seed), "steps": spec.steps_for(model, method),
                             "init_from": init_from, "overrides": spec.overrides_for(model, method)}, after))
    return jobs


def plan(spec: Spec) -> list[Job]:
    import chained_policy as cp

    out = Path(spec.out)
    jobs = []
    learned = [m for m in spec.methods if m != "expert"]
    resolution = cp.default_config(spec.preset)["image_size"]  # the demos' images: the preset's

    def demo_job(task: str) -> Job:
        return Job("demos", f"demos {task}", {"task": task, "episodes": spec.demos, "out": str(out / "demos" / task),
                                              "resolution": resolution, "perturbation": spec.demo_perturbation,
                                              "keyframe_views": spec.demo_keyframe_views}, [])

    if spec.multi_task and learned:
        jobs += [demo_job(task) for task in spec.tasks] + _train_jobs(spec, MULTI_TASK, spec.tasks, learned, out)
    for task in spec.tasks:
        model = spec.model_of(task)
        if not spec.multi_task and learned:
            jobs += [demo_job(task)] + _train_jobs(spec, task, [task], learned, out)
        from tasks import registry

        cameras = [c for c in spec.cameras if c == "default" or registry.task_class(task).GROUP in spec.perturb_groups]
        for method in spec.methods:
            seeds = [None] if method == "expert" else spec.train_seeds
            for seed in seeds:
                ckpt = None if method == "expert" else checkpoint_dir(out, model, method, seed)
                for camera in cameras:
                    tag = "" if seed is None else f" seed{seed}"
                    jobs.append(Job("eval", f"eval {task} {method}{tag} {camera}",
                                    {"task": task, "method": method, "checkpoint": ckpt, "episodes": spec.episodes,
                                     "camera_perturb": camera == "perturbed", "results": str(out / "results.sqlite"),
                                     "seed_start": spec.seed_start, "macro_budget": spec.macro_budget},
                                    [] if seed is None else [train_job_name(model, method, seed)]))
    return jobs


# inference settings of a trained checkpoint, by the make_policy argument that sets them
INFERENCE_FACTORS = {"ghost.inference_points": "ghost_points", "diffuser.blend_ends": "blend_ends",
                     "diffuser.sampling_steps": "sampling_steps"}


@dataclasses.dataclass
class Ablation:
    name: str
    base: str
    tasks: list[str]
    method: str
    factor: str
    values: list
    default: object
    episodes: int
    out: str
    workers: int = 1
    train_seed: int = 0
    camera: str = "default"
    steps: int | None = None  # training steps of the arms that train (default: the base's for the method)

    @staticmethod
    def load(path: str | Path) -> "Ablation":
        ab = Ablation(**_read_spec(path, Ablation))
        base = ab.base_spec()
        if ab.method not in LEARNED_METHODS:
            raise ValueError(f"{path}: method {ab.method!r}; an ablation varies a learned method: {', '.join(LEARNED_METHODS)}")
        if base.multi_task:
            raise ValueError(f"{path}: the base spec {ab.base} trains one multi-task model; an ablation varies per-task "
                             "models (use a benchmark spec without multi_task as its base)")
        if ab.method not in base.methods:
            raise ValueError(f"{path}: the base spec {ab.base} does not train {ab.method}")
        outside = [t for t in ab.tasks if t not in base.tasks]
        if outside:
            raise ValueError(f"{path}: tasks {outside} are not in the base spec {ab.base}")
        if ab.default not in ab.values:
            raise ValueError(f"{path}: default {ab.default!r} is not among the values {ab.values}")
        if ab.camera not in CAMERAS:
            raise ValueError(f"{path}: unknown camera setting {ab.camera!r}; use {', '.join(CAMERAS)}")
        if ab.factor == "diffuser.blend_ends" and (ab.method == "act3d_planner" or not all(isinstance(v, bool) for v in ab.values)):
            raise ValueError(f"{path}: diffuser.blend_ends takes true / false, for a method with a denoiser (not act3d_planner)")
        if ab.factor == "diffuser.sampling_steps" and (ab.method == "act3d_planner" or not all(
                v == "ddpm" or (isinstance(v, int) and not isinstance(v, bool) and v >= 2) for v in ab.values)):
            raise ValueError(f"{path}: diffuser.sampling_steps takes \"ddpm\" (all K steps, the paper's sampler) or a "
                             "number of DDIM steps >= 2, for a method with a denoiser (not act3d_planner)")
        if ab.factor not in INFERENCE_FACTORS:
            import chained_policy as cp

            from harness.training import apply_override

            cfg = cp.default_config(base.preset, ab.method)
            for v in ab.values:
                try:
                    apply_override(cfg, f"{ab.factor}={json.dumps(v)}")
                    cp.validate_config(cfg)
                except Exception as e:  # noqa: BLE001 - said with the spec's name
                    raise ValueError(f"{path}: {ab.factor}={v!r}: {e}") from e
        return ab

    def base_spec(self) -> Spec:
        return Spec.load(self.base)

    def arms(self) -> list[str]:
        return [arm_label(self.method, self.factor, v) for v in self.values]


def plan_ablation(ab: Ablation) -> list[Job]:
    """The base's demo and training jobs these arms need (idempotent: done ones return at
    once), the arms' own training jobs, and one evaluation job per (task, arm)."""
    base = ab.base_spec()
    base.tasks = list(ab.tasks)
    uses_head = ab.method in HEAD_METHODS and "act3d_planner" in base.methods
    base.methods = [m for m in base.methods if m == ab.method or (uses_head and m == "act3d_planner")]
    base.train_seeds = [ab.train_seed]
    jobs = [j for j in plan(base) if j.kind != "eval"]
    seed = ab.train_seed
    for task in ab.tasks:
        for value, arm in zip(ab.values, ab.arms()):
            inference, ckpt, after = {}, checkpoint_dir(base.out, task, ab.method, seed), train_job_name(task, ab.method, seed)
            if ab.factor in INFERENCE_FACTORS:
                inference = {INFERENCE_FACTORS[ab.factor]: value}
            elif value != ab.default:
                tag = json.dumps(value, separators=(",", ":"))
                ckpt = str(Path(ab.out) / "checkpoints" / task / ab.method / f"{ab.factor}={tag}" / f"seed{seed}")
                init_from = None
                deps = [f"demos {task}"]
                if uses_head:
                    init_from = checkpoint_dir(base.out, task, "act3d_planner", seed)
                    deps.append(train_job_name(task, "act3d_planner", seed))
                after = f"train {task} {arm}"
                jobs.append(Job("train", after, {"task": task, "method": ab.method, "preset": base.preset, "seed": seed,
                                                 "demos": [str(Path(base.out) / "demos" / task)], "out": ckpt,
                                                 "steps": ab.steps or base.steps_for(task, ab.method), "init_from": init_from,
                                                 "overrides": {**base.overrides_for(task, ab.method), ab.factor: value}}, deps))
            jobs.append(Job("eval", f"eval {task} {arm} {ab.camera}",
                            {"task": task, "method": ab.method, "checkpoint": ckpt, "episodes": ab.episodes,
                             "camera_perturb": ab.camera == "perturbed", "results": str(Path(ab.out) / "results.sqlite"),
                             "seed_start": base.seed_start, "macro_budget": base.macro_budget,
                             "arm": arm, "inference": inference}, [after]))
    return jobs


def load(path: str | Path) -> Spec | Ablation:
    """A benchmark spec, or an ablation spec (one with a `factor`)."""
    return Ablation.load(path) if "factor" in _read_toml(path) else Spec.load(path)
