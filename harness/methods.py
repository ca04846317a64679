"""The methods and presets, named once for the Python side (the crate's config.rs names the
same learned methods and presets, `chained_policy.METHODS` / `PRESETS`; a test holds the two
equal). Plain constants, so the command line builds its choices without loading libtorch."""

# the learned methods (MODEL.md, "Methods"), in the order tables and plots list them
LEARNED_METHODS = ("chained_diffuser", "act3d_planner", "act3d_regression", "openloop_diffusion")
# the scripted expert behind the policy interface; expert_keyposes: its keyposes reached as
# act3d_planner reaches its own (the ceiling of keypose-only execution)
EXPERT_METHODS = ("expert", "expert_keyposes")
# a policy server of the policy protocol (docs/POLICY_PROTOCOL.md); rows "remote:METHOD"
REMOTE_METHOD = "remote"
EVAL_METHODS = LEARNED_METHODS + EXPERT_METHODS + (REMOTE_METHOD,)
# what a benchmark sweep runs, in the order every table and plot lists it: the learned
# methods, then the expert
METHOD_ORDER = LEARNED_METHODS + ("expert",)
PRESETS = ("smoke", "cpu", "paper")


def in_table_order(labels) -> list[str]:
    """Method labels as tables list them: METHOD_ORDER's first, then any other (a remote
    policy's "remote:METHOD", an ablation arm's "METHOD FACTOR=VALUE") sorted."""
    labels = set(labels)
    return [m for m in METHOD_ORDER if m in labels] + sorted(labels - set(METHOD_ORDER))
