"""Engine models: the protocol, the reference turbofan, hypotheses, discretization."""
from ._augmented import AugmentedModel, load_model, make_engine, model_from_data, noise_profiles, noise_spec
from ._discretize import check_dt, zoh
from ._noise import NoiseCheck, check_noise, measure_noise
from ._hypotheses import (
    HYPOTHESIS_KINDS,
    Hypothesis,
    dump_hypotheses,
    hypotheses_from_data,
    hypotheses_to_data,
    load_hypotheses,
)
from ._protocol import Channel, Model, check_shape, rk4_predict
from ._turbofan import NOISE_PROFILES, SENSOR_TAU, Turbofan, custom_sigma, load_engine_data, load_health_data

__all__ = sorted([
    "AugmentedModel",
    "Channel",
    "HYPOTHESIS_KINDS",
    "Hypothesis",
    "Model",
    "NoiseCheck",
    "NOISE_PROFILES",
    "SENSOR_TAU",
    "Turbofan",
    "check_dt",
    "check_noise",
    "check_shape",
    "custom_sigma",
    "dump_hypotheses",
    "hypotheses_from_data",
    "hypotheses_to_data",
    "load_engine_data",
    "load_health_data",
    "load_hypotheses",
    "load_model",
    "make_engine",
    "measure_noise",
    "model_from_data",
    "noise_profiles",
    "noise_spec",
    "rk4_predict",
    "zoh",
])
