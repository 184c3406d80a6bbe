"""Future prediction end to end: state sources, the prediction pipeline and baselines, scoring, ``eval-future``.

See :mod:`wamwarp.evaluation.pipeline` (π → W → render, the baselines), :mod:`.sources` (where s_t comes from),
:mod:`.scoring` (PSNR / SSIM / LPIPS and their dyn-* variants) and :mod:`.future` (the ``eval-future`` driver);
``docs/evaluation.md`` describes the protocol.
"""

from .pipeline import METHODS, UNDERLAYS, FuturePipeline, MethodOutput, reproject_frame
from .scoring import score_prediction, summarise
from .sources import GroundTruthLiftSource, StateSource

__all__ = ["METHODS", "UNDERLAYS", "FuturePipeline", "MethodOutput", "reproject_frame", "score_prediction",
           "summarise", "GroundTruthLiftSource", "StateSource"]
