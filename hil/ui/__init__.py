"""``fkdrl ui``: a local web page on the application layer (:mod:`hil.app`).

:mod:`hil.ui.server` translates HTTP into calls on :class:`hil.app.controller.RunController`
and :mod:`hil.app.recordings`; the pages are plain HTML and JavaScript in ``static/``, served
from the package (no build step, nothing fetched from the network). Needs the ``ui`` extra
(FastAPI and uvicorn).
"""
