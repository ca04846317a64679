"""The benchmark harness: CLI, cameras, demos, evaluation, reports."""
