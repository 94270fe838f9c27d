"""Test-only stages for the engine tests: tiny, deterministic, and controllable."""
