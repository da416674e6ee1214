"""Training data: clips of T consecutive frames from rendered sequences, cropped and augmented.

A clip is a dict of float32 tensors (``torch.utils.data`` collates a batch to (N, T, ...))::

    color, albedo, normal, reference   (T, 3, h, w)   linear HDR / [0, 1] / camera space
    depth                              (T, 1, h, w)   linear view depth, 0 = escaped
    motion                             (T, 2, h, w)   backward, pixels, x right, y down
    depth_scale                        (T, 1, 1, 1)   frame_depth_scale of the WHOLE frame

Augmentation is one of the 8 symmetries of the square (optional horizontal flip, then k
counter-clockwise quarter turns as displayed), the same for every frame and buffer of a clip.
Vector buffers are transformed with the image: motion is an image-space vector (y down);
the normal's (X, Y) is a camera-space vector with +Y **up**, i.e. the image vector
(X, -Y), transformed and converted back. Z, depth and the depth scale are unchanged.

Sample thinning (``SequenceClips(thin=(q, p_min))``, ``fovden train --thin-input``): with
probability ``q`` a training clip's noisy colour is thinned as in Russian roulette,
``color * B / p`` with ``B ~ Bernoulli(p)`` drawn per pixel and frame (the same for the three
channels) and ``p ~ U(p_min, 1)`` drawn per clip. ``E[color * B / p] = color``, so the input stays
unbiased and the Noise2Noise argument (Lehtinen et al. 2018) holds; the clip then looks like a
render at ``p`` samples per pixel of which most pixels received none and a few received a sample
``1/p`` times brighter, which is what 1 spp looks like in scenes lit by small or distant
emitters (docs/method.md, "Sample thinning"). The reference and the G-buffer are not touched.

Exposure and colour augmentation (``SequenceClips(exposure_stops=E, permute_colour=True)``,
``fovden train --augment-exposure E --augment-colour``; docs/method.md): radiance has no absolute
unit, and a scene never seen in training can be 100x brighter or darker than any that was, with
another colour of light. With ``E > 0`` a training clip's noisy colour **and** its reference are
multiplied by one factor ``2**u``, ``u ~ U(-E, E)`` per clip (a render of the same scene with
every emitter scaled: the Noise2Noise pair stays a pair); with ``permute_colour`` the R, G, B
channels of colour, albedo and reference are permuted together by one random permutation per
clip (the scene with its spectra permuted, what Intel Open Image Denoise's training does to its
colour inputs). Both are the same for every frame of the clip; the G-buffer's normal, depth and
motion are not touched.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import torch

from ..errors import SequenceError
from ..model.features import frame_depth_scale
from ..sequence import SEQUENCE_JSON, Sequence, open_sequence

#: How many directory levels below --data / --val are searched for sequences.
SEARCH_DEPTH = 3
#: Layers a training clip reads, in the order of the clip dict.
CLIP_LAYERS = ("color", "albedo", "normal", "depth", "motion", "reference")
#: Layers that carry radiance (scaled by the exposure augmentation).
RADIANCE_LAYERS = ("color", "reference")
#: Layers whose channels are R, G, B (permuted together by the colour augmentation).
COLOUR_LAYERS = ("color", "albedo", "reference")


# ----------------------------------------------------------------------------- finding data

def find_sequences(path: str | os.PathLike) -> list[Path]:
    """Sequence directories under ``path``: ``path`` itself if it holds ``sequence.json``,
    else every directory below it that does, up to :data:`SEARCH_DEPTH` levels down (sorted by
    path), e.g. ``train-real/<scene>/seq_XXXX``. ``path`` may also be several directories
    joined by ``:`` (``--data train-real:train-proc``).

    Raises :class:`SequenceError` when there is none.
    """
    if isinstance(path, str) and os.pathsep in path:
        return [s for part in path.split(os.pathsep) if part for s in find_sequences(part)]
    path = Path(path)
    if not path.is_dir():
        raise SequenceError(f"{path}: not a directory; --data/--val take a sequence directory "
                            f"or a folder of sequence directories")
    if (path / SEQUENCE_JSON).is_file():
        return [path]
    found: list[Path] = []
    level = [path]
    for _ in range(SEARCH_DEPTH):
        level = sorted(p for d in level for p in d.iterdir() if p.is_dir())
        found += [p for p in level if (p / SEQUENCE_JSON).is_file()]
        level = [p for p in level if not (p / SEQUENCE_JSON).is_file()]
    found.sort()
    if not found:
        raise SequenceError(f"{path}: no sequences found (neither {SEQUENCE_JSON} here nor in any "
                            f"subdirectory); render some with 'fovden render'")
    return found


def open_training_sequences(paths: Iterable[str | os.PathLike], frames: int, crop: int) -> list[Sequence]:
    """Open sequences and check they can feed clips of ``frames`` frames cropped to ``crop`` px.

    ``crop`` 0 means whole frames. Raises :class:`SequenceError` naming the sequence for a
    missing ``reference`` layer, too few frames, or frames smaller than the crop.
    """
    seqs = []
    for p in paths:
        seq = open_sequence(p)
        if not seq.has_reference:
            raise SequenceError(f"{seq.path}: has no reference.R/G/B channels; training needs a "
                                f"high-spp reference in every frame (render with a reference spp)")
        if len(seq) < frames:
            raise SequenceError(f"{seq.path}: has {len(seq)} frames, fewer than the clip length "
                                f"{frames}; lower --frames or render longer sequences")
        if crop and (seq.width < crop or seq.height < crop):
            raise SequenceError(f"{seq.path}: frames are {seq.width}x{seq.height}, smaller than the "
                                f"crop {crop}x{crop}; lower --crop")
        seqs.append(seq)
    return seqs


# ----------------------------------------------------------------------------- augmentation

@dataclass(frozen=True)
class Augmentation:
    """An element of the dihedral group of the square: ``flip`` (mirror x), then ``rot``
    quarter turns of :func:`torch.rot90` on (H, W) (counter-clockwise as displayed).

    Pixel mapping in continuous coordinates of a W x H image: the flip sends (x, y) to
    (W - x, y); one quarter turn sends (x, y) to (y, W - x) (the image becomes H x W wide).
    """

    flip: bool = False
    rot: int = 0

    @staticmethod
    def random(generator: torch.Generator | None = None) -> "Augmentation":
        k = int(torch.randint(0, 8, (1,), generator=generator))
        return Augmentation(flip=bool(k & 4), rot=k & 3)

    def image(self, x: torch.Tensor) -> torch.Tensor:
        """Move the pixels of (..., C, H, W) ``x``; channels untouched."""
        if self.flip:
            x = x.flip(-1)
        return torch.rot90(x, self.rot, dims=(-2, -1)) if self.rot else x

    def image_vector(self, v: torch.Tensor) -> torch.Tensor:
        """Transform an image-space vector field (..., 2, H, W), components (x right, y down)."""
        v = self.image(v)
        vx, vy = v[..., 0:1, :, :], v[..., 1:2, :, :]
        if self.flip:
            vx = -vx                       # (x, y) -> (W - x, y): dx -> -dx
        for _ in range(self.rot):
            vx, vy = vy, -vx               # (x, y) -> (y, W - x): (dx, dy) -> (dy, -dx)
        return torch.cat((vx, vy), dim=-3)

    def motion(self, m: torch.Tensor) -> torch.Tensor:
        """Backward motion (..., 2, H, W) in pixels: an image-space vector."""
        return self.image_vector(m)

    def normal(self, n: torch.Tensor) -> torch.Tensor:
        """Camera-space normals (..., 3, H, W), +Y up: (X, Y) is the image vector (X, -Y)."""
        flip_y = torch.tensor([1.0, -1.0], dtype=n.dtype, device=n.device).view(2, 1, 1)
        xy = self.image_vector(n[..., 0:2, :, :] * flip_y) * flip_y
        return torch.cat((xy, self.image(n[..., 2:3, :, :])), dim=-3)

    def clip(self, clip: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Apply to every buffer of a clip dict (see the module docstring)."""
        out = {}
        for name, x in clip.items():
            if name == "motion":
                out[name] = self.motion(x)
            elif name == "normal":
                out[name] = self.normal(x)
            elif name == "depth_scale":
                out[name] = x
            else:
                out[name] = self.image(x)
        return out


# ----------------------------------------------------------------------------- data set

class _FrameCache:
    """Least-recently-used cache of decoded frames ((C, H, W) tensors per layer + depth scale)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._items: OrderedDict = OrderedDict()

    def get(self, seq: Sequence, key: tuple[int, int]) -> dict[str, torch.Tensor]:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        frame = seq.read_frame(key[1], layers=CLIP_LAYERS)
        item = {name: frame.layers[name][0] for name in CLIP_LAYERS}
        item["depth_scale"] = frame_depth_scale(frame.layers["depth"])[0]   # (1, 1, 1), whole frame
        if self.capacity > 0:
            self._items[key] = item
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        return item


def scale_exposure(clip: dict[str, torch.Tensor], factor: float) -> dict[str, torch.Tensor]:
    """``clip`` with its radiance layers (``color``, ``reference``) multiplied by ``factor`` (> 0)."""
    if not factor > 0.0:
        raise ValueError(f"exposure factor must be > 0, got {factor}")
    return {k: (v * factor if k in RADIANCE_LAYERS else v) for k, v in clip.items()}


def permute_colour_channels(clip: dict[str, torch.Tensor], order: Iterable[int]) -> dict[str, torch.Tensor]:
    """``clip`` with the RGB channels of ``color``, ``albedo`` and ``reference`` (dim -3 of each
    (T, 3, h, w) buffer) reordered by ``order``, a permutation of (0, 1, 2)."""
    order = list(order)
    if sorted(order) != [0, 1, 2]:
        raise ValueError(f"colour order must be a permutation of (0, 1, 2), got {order}")
    return {k: (v[..., order, :, :] if k in COLOUR_LAYERS else v) for k, v in clip.items()}


def thin_samples(color: torch.Tensor, keep: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Russian-roulette thinning of per-pixel samples: ``color * B / keep``, ``B ~ Bernoulli(keep)``.

    Args:
        color: (T, C, H, W) or (C, H, W) linear radiance; one draw per pixel (and frame),
            shared by the C channels.
        keep: the probability that a pixel keeps its sample, in (0, 1]; 1 returns ``color``.

    Returns:
        A new tensor of ``color``'s shape whose expectation is ``color``.
    """
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep probability must be in (0, 1], got {keep}")
    if keep == 1.0:
        return color
    shape = color.shape[:-3] + (1,) + color.shape[-2:]
    mask = torch.rand(shape, generator=generator, dtype=color.dtype) < keep
    return color * mask.to(color.dtype) / keep


class SequenceClips(torch.utils.data.Dataset):
    """Clips of ``frames`` consecutive frames, one per (sequence, start frame).

    Args:
        paths: sequence directories (see :func:`find_sequences`).
        frames: clip length T (training uses T >= 6).
        crop: square crop size in pixels; 0 = whole frames.
        random: True for training (random crop position and augmentation, every start frame);
            False for validation (centred crop, no augmentation, non-overlapping clips from
            frame 0, so the validation loss is comparable across evaluations).
        max_clips: keep at most this many clips (evenly spread; validation), None = all.
        cache_frames: decoded frames kept in memory per process (0 = none).
        thin: ``(q, p_min)``: with probability ``q`` a clip's colour is thinned by
            :func:`thin_samples` with a keep probability drawn from U(p_min, 1) (training only;
            ``random=False`` never thins). None or q = 0: off.
        exposure_stops: ``E >= 0``: colour and reference scaled by ``2**U(-E, E)`` per clip
            (:func:`scale_exposure`; training only). 0: off.
        permute_colour: the RGB channels of colour, albedo and reference permuted by one random
            permutation per clip (:func:`permute_colour_channels`; training only).
    """

    def __init__(self, paths: Iterable[str | os.PathLike], frames: int, crop: int, random: bool = True,
                 max_clips: int | None = None, cache_frames: int = 0,
                 thin: tuple[float, float] | None = None, exposure_stops: float = 0.0,
                 permute_colour: bool = False):
        if frames < 1:
            raise ValueError(f"clip length must be >= 1, got {frames}")
        if thin is not None and not (0.0 <= thin[0] <= 1.0 and 0.0 < thin[1] <= 1.0):
            raise ValueError(f"thin = (probability in [0, 1], smallest keep probability in (0, 1]), got {thin}")
        self.thin = thin if thin is not None and thin[0] > 0 else None
        if not 0.0 <= exposure_stops <= 20.0:
            raise ValueError(f"exposure augmentation range must be in [0, 20] stops, got {exposure_stops}")
        self.exposure_stops, self.permute_colour = float(exposure_stops), bool(permute_colour)
        self.sequences = open_training_sequences(list(paths), frames, crop)
        self.frames, self.crop, self.random = frames, crop, random
        step = 1 if random else frames
        self.clips = [(si, s) for si, seq in enumerate(self.sequences)
                      for s in range(0, len(seq) - frames + 1, step)]
        if max_clips is not None and len(self.clips) > max_clips:
            stride = len(self.clips) / max_clips
            self.clips = [self.clips[int(i * stride)] for i in range(max_clips)]
        self._cache = _FrameCache(cache_frames)

    def __len__(self) -> int:
        return len(self.clips)

    def _window(self, seq: Sequence) -> tuple[int, int, int, int]:
        """(y0, x0, h, w) of the crop."""
        if not self.crop:
            return 0, 0, seq.height, seq.width
        c = self.crop
        if self.random:
            y0 = int(torch.randint(0, seq.height - c + 1, (1,)))
            x0 = int(torch.randint(0, seq.width - c + 1, (1,)))
        else:
            y0, x0 = (seq.height - c) // 2, (seq.width - c) // 2
        return y0, x0, c, c

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        si, start = self.clips[index]
        seq = self.sequences[si]
        y0, x0, h, w = self._window(seq)
        frames = [self._cache.get(seq, (si, start + t)) for t in range(self.frames)]
        clip = {}
        for name in CLIP_LAYERS:
            clip[name] = torch.stack([f[name][:, y0:y0 + h, x0:x0 + w] for f in frames]).contiguous()
        clip["depth_scale"] = torch.stack([f["depth_scale"] for f in frames])   # (T, 1, 1, 1)
        if self.random:
            clip = {k: v.contiguous() for k, v in Augmentation.random().clip(clip).items()}
            if self.thin is not None and float(torch.rand(())) < self.thin[0]:
                keep = self.thin[1] + (1.0 - self.thin[1]) * float(torch.rand(()))
                clip["color"] = thin_samples(clip["color"], keep)
            if self.exposure_stops > 0:
                u = (2.0 * float(torch.rand(())) - 1.0) * self.exposure_stops
                clip = scale_exposure(clip, 2.0 ** u)
            if self.permute_colour:
                clip = permute_colour_channels(clip, torch.randperm(3).tolist())
        return clip
