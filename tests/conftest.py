"""Tests run in float64 (jax_enable_x64) and cache derived files in a temporary folder."""

import os
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("JAXPOSE_CACHE", tempfile.mkdtemp(prefix="jaxpose-test-cache-"))
