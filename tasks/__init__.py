"""The task suite: RLBench-style tasks rebuilt procedurally in ManiSkill3."""
