"""The fine-tuning kit: design traces -> SFT dataset -> LoRA adapter -> GGUF."""
