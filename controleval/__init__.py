"""ControlEval: the benchmark tasks, methods, resumable runner and reports."""
