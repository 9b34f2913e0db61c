"""The sensor noise profile a command runs with: given, recorded, or measured from the data."""
from __future__ import annotations

import numpy as np

from kfbank.models import check_noise, make_engine, noise_profiles

from .recording import recorded_noise

__all__ = ["engine_for_recording", "noise_of"]


def noise_of(engine) -> str | None:
    """The sensor noise profile of the engine (of its base, for a model file's)."""
    return getattr(getattr(engine, "base", engine), "noise", None)


def engine_for_recording(path, model, noise: str | None, t: np.ndarray, Y: np.ndarray):
    """The engine to run over a recording, and the report's account of its noise profile.

    The profile: ``noise`` if given; else the one a kfbank node or ``kfbank simulate``
    wrote the recording with; else the profile whose sigmas the readings ``Y`` (at times
    ``t``) have, measured from the data alone (``kfbank.models.check_noise``), if one
    fits; else the model file's, else test-stand. The measurement is reported either
    way, with a warning where the profile in use does not fit it."""
    source = "given" if noise else None
    if noise is None:
        noise = recorded_noise(path)
        source = "recording" if noise else None
    engine = make_engine(model, noise=noise)
    check = check_noise(t, Y, tuple(c.name for c in engine.outputs), noise_profiles(engine))
    if source is None:
        fits = check.best is not None and not check.mismatched(check.best)
        if fits and check.best != noise_of(engine):
            engine = make_engine(model, noise=check.best)
        source = "measured" if fits else ("model file" if model else "default")
    return engine, {"source": source, **check.to_dict(noise_of(engine))}
