"""Prompt templates (plain text with named placeholders), shipped as package data."""
