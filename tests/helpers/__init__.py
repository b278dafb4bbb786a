"""Test-only helpers shared by the training, checkpoint-kill, multi-device and CLI tests."""
