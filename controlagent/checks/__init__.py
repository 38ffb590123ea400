"""Checks of the model's written text: the steps it claims, their arithmetic, its brackets."""
