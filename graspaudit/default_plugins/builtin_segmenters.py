"""Built-in hand segmenters: ``skin`` (colour and height) and ``sim-unet`` (learned, simulated hands)."""

from __future__ import annotations

import numpy as np

from graspaudit.hookspecs import hookimpl
from graspaudit.observation import Observation
from graspaudit.qfaap.segment import HandSegmenter, skin_segmenter


def _sim_unet(observation: Observation) -> np.ndarray:
    from graspaudit.qfaap.learned import sim_unet_segmenter  # its weights load on first use

    return sim_unet_segmenter(observation)


SEGMENTERS = (
    HandSegmenter("skin", "skin-coloured pixels above the fitted table plane (a baseline: skin-like objects pass)",
                  skin_segmenter),
    HandSegmenter("sim-unet", "a small U-Net on colour and height, trained on the simulator's hand proxy "
                  "(simulated scenes only)", _sim_unet),
)


@hookimpl
def register_segmenters(register):
    for segmenter in SEGMENTERS:
        register(segmenter)
