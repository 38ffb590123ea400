"""The control math: plants, the controller family, requirements, and the evaluator that measures a loop."""
