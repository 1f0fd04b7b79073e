"""What a dataset folder was rendered from, read back from its manifest: the camera, the lighting and the model
(checked against the manifest's digest). The refinement renders hypotheses with exactly these."""

from __future__ import annotations

from jaxpose.datasets import store

__all__ = ["dataset_camera", "dataset_lighting", "dataset_model"]


def dataset_camera(ds: store.Dataset):
    """The dataset's camera (:class:`jaxpose.pose.Camera`)."""
    return ds.camera()


def dataset_lighting(ds: store.Dataset):
    """The dataset's lighting (:class:`jaxpose.render.Lighting`), as its manifest records it."""
    from jaxpose.render import Lighting

    fields = dict(ds.manifest["params"]["lighting"])
    for key in ("sun", "fill_direction"):
        fields[key] = tuple(fields[key])
    return Lighting(**fields)


def dataset_model(ds: store.Dataset, model=None):
    """The model a dataset was rendered from: ``model`` (a path or Model), or the Tango when the manifest says
    so; refused when its digest is not the manifest's (refining against another model is meaningless)."""
    from jaxpose.datasets.recipes import model_digest
    from jaxpose.render import scene

    info = ds.manifest["params"]["model"]
    if model is None:
        if info["name"] != "tango":
            raise ValueError(f"{ds.path} was rendered from model {info['name']!r}: pass it with --model PATH")
        model = scene.tango()
    elif not isinstance(model, scene.Model):
        model = scene.load(model)
    if model_digest(model) != info["sha256"]:
        raise ValueError(
            f"the model {model.name!r} is not the one {ds.path} was rendered from (sha256 {info['sha256'][:12]}...)"
        )
    return model
