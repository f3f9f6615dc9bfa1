"""The loop's public face: the model's data (``exjax.model``), Config -> Model
(``exjax.build``) and the loop wired from its stages (``exjax.loop``: ``plant``,
``estimator``, ``observer``, ``control`` and ``monitor``), in one namespace.
``build_model(config)`` makes the traced model once (IK, Omega_eta, templates, the a-priori
tube); ``rollout(model, sample, spec)`` runs one dig as a fixed-length ``lax.scan`` and
returns per-control-step arrays; it ``vmap``s over samples unchanged.
"""
from __future__ import annotations

from exjax.build import (GainsKey, apriori_tube, arms_of, build_model, noise_from_key, nominal_payload,  # noqa: F401
                         nominal_sample, reference, soil_of, tube_defined, with_gains)
from exjax.loop import ROUND_OUT, Step, as_arrays, n_noise, rollout, true_arm  # noqa: F401
from exjax.model import (Bounds, ControllerModel, EstimatorModel, LoopSpec, Model, Reference, Sample,  # noqa: F401
                         spec_of)
