"""Test-wide set-up: the CLI's CPU flags (so in-process runs see the devices ``ehss`` sees),
then 64-bit mode on before any array is made (float32 runs cast explicitly)."""

import ehss_jax

ehss_jax.configure_cpu()
ehss_jax.enable_x64()
