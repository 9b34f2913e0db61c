"""The sensor noise a command runs with: given, recorded, or measured from the data."""
from __future__ import annotations

import math

import numpy as np

from kfbank.models import NOISE_PROFILES, check_noise, make_engine, noise_profiles

from .recording import recorded_noise

__all__ = ["MEASURED", "engine_for_recording", "noise_of"]

MEASURED = "measured"  # replay's and msd's --noise: the sigmas measured from the readings


def noise_of(engine) -> str | None:
    """The sensor noise profile of the engine (of its base, for a model file's):
    a profile name, ``"custom"`` for a stand's own sigmas, None for a model without."""
    return getattr(getattr(engine, "base", engine), "noise", None)


def engine_for_recording(path, model, noise, t: np.ndarray, Y: np.ndarray):
    """The engine to run over a recording, and the report's account of its sensor noise.

    The noise: ``noise`` if given (a profile name, or ``"measured"``: each channel's sigma
    as measured from the readings); else what a kfbank node or ``kfbank simulate`` wrote
    the recording with; else the profile whose sigmas the readings ``Y`` (at times ``t``)
    have, measured from the data alone (``kfbank.models.check_noise``), if one fits; else,
    where none does, the measured sigmas. The measurement is reported either way, with a
    warning where the noise in use does not fit it."""
    source = "given" if noise else None
    if noise is None:
        noise = recorded_noise(path)
        source = "recording" if noise else None
    engine = make_engine(model, noise=None if noise == MEASURED else noise)
    outputs = tuple(c.name for c in engine.outputs)
    check = check_noise(t, Y, outputs, noise_profiles(engine))
    if noise == MEASURED or source is None:
        fits = check.best in NOISE_PROFILES and not check.mismatched(check.best)
        if noise != MEASURED and fits:
            source = "measured"
            if check.best != noise_of(engine):
                engine = make_engine(model, noise=check.best)
        else:  # the stand's own: each channel as measured (one too sparse to measure: its test-stand figure)
            own = {ch: v for ch, v in check.measured.items() if math.isfinite(v) and v > 0}
            engine = make_engine(model, noise=own)
            source = "measured sigmas" if noise == MEASURED else "measured sigmas (no profile fits)"
            check = check_noise(t, Y, outputs, noise_profiles(engine))
    return engine, {"source": source, **check.to_dict(noise_of(engine))}
