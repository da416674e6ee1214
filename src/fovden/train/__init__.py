"""Training of the multi-scale temporal denoiser (issue #4).

* :mod:`.data` - sequences on disk -> random clips of T frames (crops, dihedral augmentation).
* :mod:`.unroll` - :func:`denoise_step`, the one per-frame step shared by training and inference.
* :mod:`.losses` - Noise2Noise-style relative L2, spatial and temporal, on every layer.
* :mod:`.trainer` - Adam, warm-up + cosine schedule, checkpoints/resume, CSV log, DDP.
* :mod:`.validate` - the validation table (noisy / ours / OIDN) and the training record.
* :mod:`.synthetic` - tiny procedural sequences for tests and smoke runs.
"""

from .unroll import FrameInputs, RecurrentState, denoise_step, layer_radiances, unroll

__all__ = ["FrameInputs", "RecurrentState", "denoise_step", "layer_radiances", "unroll"]
