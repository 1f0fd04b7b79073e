"""Flax AlexNet against a reference PyTorch forward pass of the same (random) weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxpose.learn import alexnet
from jaxpose.learn.conv import conv_jit

torch = pytest.importorskip("torch", reason="the reference forward pass needs PyTorch (pip install torch==2.13.0)")
nn = torch.nn


def torch_alexnet(variant: str, num_classes: int = 10, hidden: int = 64):
    """The reference networks, written from the papers' and torchvision's definitions."""
    torch.manual_seed(0)
    if variant == "torchvision":
        features = nn.Sequential(
            nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
            nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2),
        )  # fmt: skip
        classifier = nn.Sequential(
            nn.Dropout(0.5), nn.Linear(9216, hidden), nn.ReLU(),
            nn.Dropout(0.5), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, num_classes),
        )  # fmt: skip
    else:
        lrn = nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0)
        features = nn.Sequential(
            nn.Conv2d(3, 96, 11, 4, 0), nn.ReLU(), lrn, nn.MaxPool2d(3, 2),
            nn.Conv2d(96, 256, 5, padding=2, groups=2), nn.ReLU(), lrn, nn.MaxPool2d(3, 2),
            nn.Conv2d(256, 384, 3, padding=1), nn.ReLU(),
            nn.Conv2d(384, 384, 3, padding=1, groups=2), nn.ReLU(),
            nn.Conv2d(384, 256, 3, padding=1, groups=2), nn.ReLU(), nn.MaxPool2d(3, 2),
        )  # fmt: skip
        classifier = nn.Sequential(
            nn.Linear(9216, hidden), nn.ReLU(), nn.Dropout(0.5),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Dropout(0.5), nn.Linear(hidden, num_classes),
        )  # fmt: skip
    model = nn.Sequential()
    model.features, model.flatten, model.classifier = features, nn.Flatten(), classifier
    return model.eval()


def torch_forward(model, x_nhwc):
    with torch.no_grad():
        return model(torch.from_numpy(np.ascontiguousarray(x_nhwc.transpose(0, 3, 1, 2)))).numpy()


def to_bvlc_dict(model) -> dict:
    """The torch weights in the bvlc_alexnet.npy layout (HWIO kernels, fc rows in HWC order)."""
    convs = [m for m in model.features if isinstance(m, nn.Conv2d)]
    fcs = [m for m in model.classifier if isinstance(m, nn.Linear)]
    out = {}
    for i, c in enumerate(convs):
        out[f"conv{i + 1}"] = [c.weight.detach().numpy().transpose(2, 3, 1, 0), c.bias.detach().numpy()]
    w6 = fcs[0].weight.detach().numpy()  # (out, C*6*6) in CHW order
    w6 = w6.reshape(-1, 256, 6, 6).transpose(2, 3, 1, 0).reshape(9216, -1)  # rows in HWC order
    out["fc6"] = [w6, fcs[0].bias.detach().numpy()]
    for name, fc in zip(("fc7", "fc8"), fcs[1:], strict=True):
        out[name] = [fc.weight.detach().numpy().T, fc.bias.detach().numpy()]
    return out


def assert_close(got, want):
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(0).normal(size=(2, 227, 227, 3)).astype(np.float32)


def flax_model(variant):
    m = alexnet.AlexNet(variant, num_classes=10, hidden=64, rngs=nnx.Rngs(0))
    m.eval()
    return m


def test_torchvision_variant_matches_torch_through_a_pth_file(tmp_path, images):
    ref = torch_alexnet("torchvision")
    path = tmp_path / "alexnet.pth"
    torch.save(ref.state_dict(), path)
    model = flax_model("torchvision")
    alexnet.set_weights(model, alexnet.torchvision_to_params(alexnet.load_torchvision_pth(path)))
    got = np.asarray(model(jnp.asarray(images)))
    assert_close(got, torch_forward(ref, images))


def test_original_variant_matches_torch_through_a_bvlc_npy_file(tmp_path, images):
    ref = torch_alexnet("original")
    path = tmp_path / "bvlc_alexnet.npy"
    np.save(path, to_bvlc_dict(ref), allow_pickle=True)
    model = flax_model("original")
    alexnet.set_weights(model, alexnet.bvlc_to_params(alexnet.load_bvlc_npy(path)))
    want = torch_forward(ref, images)
    assert_close(np.asarray(model(jnp.asarray(images))), want)
    # The fc6 row order matters: taking the HWC rows as they are (a naive transpose) is wrong.
    naive = alexnet.bvlc_to_params(alexnet.load_bvlc_npy(path))
    naive["fc6"] = (to_bvlc_dict(ref)["fc6"][0], naive["fc6"][1])
    alexnet.set_weights(model, naive)
    assert not np.allclose(np.asarray(model(jnp.asarray(images))), want, rtol=1e-3)


def test_lrn_matches_torch():
    x = np.random.default_rng(1).normal(size=(2, 5, 5, 12)).astype(np.float32) * 30
    want = nn.LocalResponseNorm(5, 1e-4, 0.75, 1.0)(torch.from_numpy(x.transpose(0, 3, 1, 2))).numpy()
    assert_close(np.asarray(alexnet.local_response_norm(jnp.asarray(x))), want.transpose(0, 2, 3, 1))


def test_pool5_and_logit_shapes():
    """The shapes of a traced forward pass (nnx.eval_shape: the same code, no arithmetic; the values are the torch
    comparisons' business)."""
    for variant, channels in (("original", 256), ("torchvision", 256)):
        m = nnx.eval_shape(lambda v=variant: alexnet.AlexNet(v, num_classes=18, hidden=2048, rngs=nnx.Rngs(0)))
        m.eval()
        x = jax.ShapeDtypeStruct((1, 227, 227, 3), jnp.float32)
        assert nnx.eval_shape(lambda m, x: m.features(x), m, x).shape == (1, 6, 6, channels)
        logits, hidden = nnx.eval_shape(lambda m, x: m.head(m.features(x), return_hidden=True), m, x)
        assert logits.shape == (1, 18) and hidden.shape == (1, 2048)


def test_preprocess_replicates_grayscale_and_normalises():
    img = np.full((1, 4, 4), 255, np.uint8)
    x = np.asarray(alexnet.preprocess(img, "torchvision"))
    assert x.shape == (1, 4, 4, 3)
    np.testing.assert_allclose(x[0, 0, 0], (1 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225]))
    np.testing.assert_allclose(
        np.asarray(alexnet.preprocess(img / 255.0, "caffe"))[0, 0, 0],
        255 - alexnet.NORMALISATION["caffe"][0] * 255,
        rtol=1e-6,
    )


def test_bad_weights_name_the_tensor(tmp_path):
    ref = torch_alexnet("torchvision")
    sd = {k: v.numpy() for k, v in ref.state_dict().items()}
    model = flax_model("torchvision")
    missing = dict(sd)
    del missing["features.8.bias"]
    with pytest.raises(alexnet.WeightsError, match=r"missing tensor\(s\) features.8.bias"):
        alexnet.torchvision_to_params(missing)
    with pytest.raises(alexnet.WeightsError, match=r"unexpected tensor\(s\) extra.weight"):
        alexnet.torchvision_to_params({**sd, "extra.weight": np.zeros(1)})
    wrong = alexnet.torchvision_to_params(sd)
    wrong["fc8"] = (np.zeros((64, 1000), np.float32), np.zeros(1000, np.float32))
    with pytest.raises(alexnet.WeightsError, match=r"fc8.weight has shape \(64, 1000\), the network needs \(64, 10\)"):
        alexnet.set_weights(model, wrong)
    with pytest.raises(alexnet.WeightsError, match="no such weights file"):
        alexnet.load_bvlc_npy(tmp_path / "absent.npy")
    with pytest.raises(alexnet.WeightsError, match="not a readable PyTorch weights file"):
        (tmp_path / "junk.pth").write_bytes(b"junk")
        alexnet.load_torchvision_pth(tmp_path / "junk.pth")


def test_bvlc_dict_names_the_missing_and_the_unknown_layer():
    layers = to_bvlc_dict(torch_alexnet("original"))
    partial = {k: v for k, v in layers.items() if k != "conv3"}
    with pytest.raises(alexnet.WeightsError, match=r"bvlc_alexnet.npy: missing tensor\(s\) conv3"):
        alexnet.bvlc_to_params(partial)
    with pytest.raises(alexnet.WeightsError, match=r"unexpected tensor\(s\) fc9"):
        alexnet.bvlc_to_params({**layers, "fc9": layers["fc8"]})


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_bvlc_loader_refuses_code_in_the_pickle(tmp_path, capsys):
    path = tmp_path / "evil.npy"
    arr = np.empty((), dtype=object)
    arr[()] = {"conv1": _Evil()}
    np.save(path, arr, allow_pickle=True)
    with pytest.raises(alexnet.WeightsError, match="unsafe"):
        alexnet.load_bvlc_npy(path)
    assert "pwned" not in capsys.readouterr().out


def test_trunk_only_import_into_a_head_of_another_size(images):
    ref = torch_alexnet("torchvision")  # 10 classes, 64 wide
    params = alexnet.torchvision_to_params(ref.state_dict())
    model = alexnet.AlexNet("torchvision", num_classes=18, hidden=32, rngs=nnx.Rngs(1))
    model.eval()
    with pytest.raises(alexnet.WeightsError, match="fc6.weight has shape"):
        alexnet.set_weights(model, params)
    alexnet.set_weights(model, params, layers=alexnet.TRUNK)
    with torch.no_grad():
        want = ref.features(torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2)))).numpy()
    assert_close(np.asarray(model.features(jnp.asarray(images))), want.transpose(0, 2, 3, 1))


@pytest.mark.parametrize("variant,convention", [("torchvision", "torchvision"), ("original", "caffe")])
def test_gray_path_matches_torch_on_replicated_normalised_channels(variant, convention):
    """features_gray folds the channel replication and normalisation into conv1: the reference replicates a gray
    image to three channels, normalises each with the convention's mean and std, and runs torch's features."""
    ref = torch_alexnet(variant)
    model = flax_model(variant)
    params = (
        alexnet.torchvision_to_params(ref.state_dict())
        if variant == "torchvision"
        else alexnet.bvlc_to_params(to_bvlc_dict(ref))
    )
    alexnet.set_weights(model, params)
    gray = np.random.default_rng(3).integers(0, 256, (3, 227, 227), dtype=np.uint8)
    mean, std = alexnet.NORMALISATION[convention]
    x = (np.repeat(gray[:, None] / 255.0, 3, axis=1) - mean[:, None, None]) / std[:, None, None]
    with torch.no_grad():
        want = ref.features(torch.from_numpy(x.astype(np.float32))).numpy().transpose(0, 2, 3, 1)
    assert_close(np.asarray(model.features_gray(gray, convention)), want)
    # float input in [0, 1] gives the same as uint8
    assert_close(np.asarray(model.features_gray(gray / 255.0, convention)), want)
    # compiled as the frozen trunk compiles it (XLA:CPU's Eigen convolutions instead of YNNPACK's)
    graphdef, state = nnx.split(model)
    trunk = conv_jit(lambda s, g: nnx.merge(graphdef, s).features_gray(g, convention))
    assert_close(np.asarray(trunk(state, gray)), want)
