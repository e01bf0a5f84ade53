"""Test-wide set-up: 64-bit mode on before any array is made (float32 runs cast explicitly)."""

import ehss_jax

ehss_jax.enable_x64()
