"""``fovden view``: a browser viewer where the pointer (or an eye tracker) is the gaze.

The server (:mod:`fovden.viewer.server`, Starlette on uvicorn) plays a sequence in a loop,
denoised live by :class:`fovden.infer.FoveatedDenoiser` around the gaze of each frame, and
streams the frames to a static page (``static/``) over a WebSocket as JPEG. Each connected page
is a :class:`~fovden.viewer.session.ViewerSession` with its own foveated and full denoisers;
:mod:`fovden.viewer.gaze` holds where a frame's gaze comes from (pointer, an external tracker,
a recorded trace); :mod:`fovden.viewer.frames` the frame reads and the OIDN cache.
The page, the endpoints and the message formats are documented in ``docs/viewer.md``.
"""

from __future__ import annotations

__all__ = ["gaze", "frames", "session", "server"]
