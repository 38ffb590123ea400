"""Typer options that several commands share, declared once (``design``, ``evaluate``, ``eval run``)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from controlagent.catalog.limits import MAX_ITERATIONS

Pm = Annotated[float, typer.Option("--pm", help="Minimum phase margin (deg).")]
Ts = Annotated[str, typer.Option("--ts", help="Settling-time window MIN:MAX (s).")]
Sse = Annotated[Optional[float], typer.Option("--sse", help="Maximum steady-state error for a unit step.")]
Gm = Annotated[Optional[float], typer.Option("--gm", help="Minimum gain margin (dB).")]
Overshoot = Annotated[Optional[float], typer.Option("--overshoot", help="Maximum overshoot (%).")]

Backend = Annotated[Optional[str], typer.Option("--backend", help="llamacpp | openai | expert (design only; for eval "
                                                "use --method expert) | a plugin (default: config, else llamacpp).")]
Model = Annotated[Optional[str], typer.Option("--model", help="Registry name or GGUF path (llamacpp), or the model "
                                              "name sent to the server (openai). Default: the embedded model.")]
Adapter = Annotated[Optional[str], typer.Option("--adapter", help="LoRA adapter, llamacpp only: registry name or GGUF "
                                                "path (default: the protocol's shipped agent on its base model; "
                                                "'none' for the bare model).")]
Protocol = Annotated[Optional[str], typer.Option("--protocol", help="paper: the model writes every number (the "
                                                 "paper's protocol); assisted: Python's design table is in the prompt. "
                                                 "Default: assisted for the LLM loop, paper for the methods that "
                                                 "run only there.")]
BaseUrl = Annotated[Optional[str], typer.Option("--base-url", help="OpenAI-compatible server URL (openai backend).")]
ApiKeyEnv = Annotated[Optional[str], typer.Option("--api-key-env", help="Name of the environment variable holding "
                                                  "the API key (openai backend).")]
MaxIter = Annotated[Optional[int], typer.Option("--max-iter", min=1, max=MAX_ITERATIONS, help="Iteration budget (default: the agent's, "
                                                "10/20/30).")]
Seed = Annotated[int, typer.Option("--seed", help="Sampling seed (eval run: also the pidtune crossover draws).")]
Temperature = Annotated[Optional[float], typer.Option("--temperature", help="Sampling temperature.")]
Compact = Annotated[Optional[bool], typer.Option("--compact/--full", help="Short prompts (default for local llama.cpp "
                                                 "models, which the shipped agent was trained on) or the full ones "
                                                 "(default for HTTP models).")]
