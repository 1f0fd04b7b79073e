"""conv_jit: the frozen trunks' compilation, XLA:CPU's Eigen convolutions instead of YNNPACK's, per function."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import correlate

from jaxpose.learn import conv
from jaxpose.learn.conv import conv_jit, conv_options


def _conv(x, w):
    return jax.lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _compiled_text(fn, *args):
    return fn.lower(*args).compile().as_text()


@pytest.fixture
def xw():
    rng = np.random.default_rng(0)
    return rng.normal(size=(2, 13, 13, 8)).astype(np.float32), rng.normal(size=(3, 3, 8, 5)).astype(np.float32)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the option is for XLA:CPU")
def test_convolutions_leave_ynnpack_and_dots_stay():
    x, w = np.ones((2, 13, 13, 64), np.float32), np.ones((3, 3, 64, 64), np.float32)  # YNNPACK takes this size
    assert "__ynn_fusion" in _compiled_text(jax.jit(_conv), x, w)  # XLA:CPU's default sends it to YNNPACK
    if conv_options() is None:
        pytest.skip("this jaxlib lacks xla_cpu_experimental_ynn_fusion_type")
    assert "__ynn_fusion" not in _compiled_text(conv_jit(_conv), x, w)
    a = np.ones((256, 512), np.float32)
    assert "__ynn_fusion" in _compiled_text(conv_jit(lambda a: a @ a.T), a)  # the head's dots keep YNNPACK


def test_same_sums_as_scipy(xw):
    """A convolution under conv_jit is the cross-correlation scipy computes, summed over input channels."""
    x, w = xw
    per = [sum(correlate(x[n, ..., c], w[..., c, o], "same") for c in range(8)) for n in range(2) for o in range(5)]
    want = np.stack(per).reshape(2, 5, 13, 13).transpose(0, 2, 3, 1)
    np.testing.assert_allclose(np.asarray(conv_jit(_conv)(x, w)), want, rtol=1e-5, atol=1e-5)


def test_keyword_form_and_donation(xw):
    x, w = xw[0], xw[1][..., :1].repeat(8, -1)  # 8 -> 8 channels: the output can take the donated input's buffer
    f = conv_jit(donate_argnums=(0,))(lambda x, w: _conv(x, w) * 2)
    np.testing.assert_allclose(np.asarray(f(jnp.asarray(x), w)), 2 * np.asarray(jax.jit(_conv)(x, w)), rtol=1e-5)


def test_environment_switch(monkeypatch):
    monkeypatch.setenv("JAXPOSE_CPU_CONV", "xla")
    assert conv_options() is None
    x, w = np.ones((2, 13, 13, 64), np.float32), np.ones((3, 3, 64, 64), np.float32)
    if jax.default_backend() == "cpu":
        assert "__ynn_fusion" in _compiled_text(conv_jit(_conv), x, w)
    monkeypatch.setenv("JAXPOSE_CPU_CONV", "fast")
    with pytest.raises(ValueError, match="JAXPOSE_CPU_CONV must be 'eigen' .* got 'fast'"):
        conv_jit(_conv)


def test_an_unknown_option_falls_back_to_the_default(monkeypatch):
    """A jaxlib that does not know the option keeps XLA's defaults instead of failing to compile."""
    monkeypatch.setattr(conv, "EIGEN_CONV", {"xla_cpu_no_such_option_anywhere": "1"})
    conv.supported.cache_clear()
    try:
        assert conv_options() is None
    finally:
        conv.supported.cache_clear()
