"""The web face: routes that only translate HTTP to the application layer (docs/ui.md).

Access: bound to 127.0.0.1, the server answers only requests addressed to the local host
(a page elsewhere cannot reach it by rebinding a name to 127.0.0.1); on any other address it
needs the token (``Authorization: Bearer``, the ``X-Fkdrl-Token`` header, or ``?token=`` once,
which sets a cookie for the page). A request that changes something (``POST``) must send
JSON: a form on another site cannot, without a cross-origin preflight this server never
grants.
"""

from __future__ import annotations

import hmac
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request, Response
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from calibration.wizard import WizardError
from hil.app import recordings
from hil.app.calibrate import WizardController, draw_wizard_view
from hil.app.calibrate_views import DropRefused, NoSuchView
from hil.app.controller import RunController
from hil.app.session import SessionError
from hil.app.views import encode_jpeg
from hil.recorder import _clean
from policies.episodes import RecordingError

STATIC = Path(__file__).parent / "static"
TOKEN_COOKIE = "fkdrl_token"
LOCAL_HOSTS = frozenset({"127.0.0.1", "localhost", "[::1]", "::1", "testserver"})
"""Host names a token-less server answers to (``testserver``: Starlette's test client)."""
EVENTS_WAIT_MAX_S = 5.0
NO_WIZARD = ("this server offers no calibration wizard (fkdrl ui serves one with --mock, or "
             "--port-device and --camera); at a terminal: fkdrl calibrate wizard")


class StartRun(BaseModel):
    episodes: int = Field(10, ge=1, le=10_000)
    #: Run with the calibration the Calibrate page made last (never a path from the request).
    wizard_calibration: bool = False


class StartWizard(BaseModel):
    steps: list[str] | None = None
    views: int = Field(15, ge=4, le=100)
    #: ``table`` (the board lying on the table) or ``hand-eye`` (carried by the arm).
    extrinsics: str = Field("table", max_length=20)


class DropView(BaseModel):
    #: The view to drop: its name (``frame00003``, ``pose03``) or its picture's.
    view: str = Field(..., min_length=1, max_length=200)
    #: The step whose result drops it: ``intrinsics``, ``extrinsics`` (hand-eye), ``marker``.
    step: str = Field("intrinsics", min_length=1, max_length=40)


class RedoStep(BaseModel):
    #: The wizard's step to run again (``servos``, ``intrinsics``, ...).
    step: str = Field(..., min_length=1, max_length=40)


class WizardAnswer(BaseModel):
    #: The number of the question answered (the status's ``question.seq``).
    seq: int
    #: ``""``: the terminal's Enter (Continue); ``"done"``: no more poses.
    text: str = Field("", max_length=20)


def _host(request: Request) -> str:
    host = request.headers.get("host", "")
    if host.startswith("["):
        return host.split("]")[0] + "]"
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def _given_token(request: Request) -> str:
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return (request.headers.get("x-fkdrl-token") or request.cookies.get(TOKEN_COOKIE)
            or request.query_params.get("token") or "")


def create_app(controller: RunController, *, token: str | None = None,
               runs_root: Path | None = None, wizard: WizardController | None = None
               ) -> FastAPI:
    """The application: pages, ``/api/...`` and the access rule above. ``token``: ``None``
    answers the local host only; otherwise every request must carry it. ``runs_root``: the
    folder the Recordings page lists (default the controller's). ``wizard``: the Calibrate
    page's (``None``: the page says the wizard is not offered here)."""
    root = Path(runs_root or controller.runs_root)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        controller.shutdown()  # the arm stops safely and the recording gets its summary
        if wizard is not None:
            wizard.shutdown()

    app = FastAPI(title="fkdrl ui", lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None)

    @app.middleware("http")
    async def access(request: Request,
                     call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        if token is None:
            if _host(request) not in LOCAL_HOSTS:
                return JSONResponse({"detail": "this server answers the local host only"},
                                    status_code=403)
        elif not hmac.compare_digest(_given_token(request).encode(), token.encode()):
            return JSONResponse({"detail": "a token is needed (?token=... or "
                                           "Authorization: Bearer ...)"}, status_code=401)
        if request.method == "POST" and not request.headers.get(
                "content-type", "").startswith("application/json"):
            return JSONResponse({"detail": "send JSON (Content-Type: application/json)"},
                                status_code=415)
        response = await call_next(request)
        if token is not None and request.query_params.get("token"):
            response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict")
        response.headers["Cache-Control"] = "no-store"
        return response

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    # -- pages ------------------------------------------------------------------------------

    @app.get("/", include_in_schema=False)
    def index() -> RedirectResponse:
        return RedirectResponse("/run")

    @app.get("/run", include_in_schema=False)
    def run_page() -> FileResponse:
        return FileResponse(STATIC / "run.html")

    @app.get("/recordings", include_in_schema=False)
    def recordings_page() -> FileResponse:
        return FileResponse(STATIC / "recordings.html")

    @app.get("/calibrate", include_in_schema=False)
    def calibrate_page() -> FileResponse:
        return FileResponse(STATIC / "calibrate.html")

    # -- the run ----------------------------------------------------------------------------

    @app.get("/api/status")
    def status() -> Any:
        return _clean(controller.status())

    @app.post("/api/run")
    def start(body: StartRun) -> Any:
        if wizard is not None and wizard.session is not None and not wizard.session.ended:
            raise HTTPException(409, "the calibration wizard is running: stop it first")
        calibration = None
        if body.wizard_calibration:
            made = None if wizard is None else wizard.session
            if made is None or made.state != "done":
                raise HTTPException(409, "no calibration was made on the Calibrate page")
            calibration = made.out
        try:
            controller.start(body.episodes, calibration=calibration)
        except SessionError as err:
            raise HTTPException(409, str(err)) from err
        return _clean(controller.status())

    @app.post("/api/run/stop")
    def stop() -> Any:
        stopping = controller.stop("Stop pressed on the page")
        return {"stopping": stopping, **_clean(controller.status())}

    @app.get("/api/episodes")
    def episodes() -> Any:
        session = controller.session
        return _clean([] if session is None else session.episodes())

    @app.get("/api/snapshot")
    def snapshot() -> Any:
        session = controller.session
        snap = None if session is None else session.snapshot()
        if snap is None:
            raise HTTPException(404, "no tick yet")
        return _clean(snap)

    @app.get("/api/events")
    def events(since: int = 0, wait: float = 0.0) -> Any:
        found, dropped = controller.events.since(
            since, timeout=min(max(wait, 0.0), EVENTS_WAIT_MAX_S))
        return _clean({"events": [e.as_dict() for e in found], "dropped": dropped,
                       "last": controller.events.last_seq})

    @app.get("/api/frame.jpg")
    def frame() -> Response:
        """The camera's newest frame with the block, target and tool drawn (drawn and
        encoded here, on the server's thread, never on the loop's)."""
        session = controller.session
        drawn = None if session is None else session.run_view()
        if drawn is None:
            raise HTTPException(404, "no camera frame yet")
        seq, image = drawn
        return Response(encode_jpeg(image), media_type="image/jpeg",
                        headers={"X-Frame-Seq": str(seq)})

    # -- the calibration wizard -------------------------------------------------------------

    def _wizard() -> WizardController:
        if wizard is None:
            raise HTTPException(501, NO_WIZARD)
        return wizard

    @app.get("/api/calibrate/status")
    def wizard_status() -> Any:
        if wizard is None:
            return {"state": "unavailable", "error": NO_WIZARD}
        return _clean(wizard.status())

    @app.post("/api/calibrate")
    def wizard_start(body: StartWizard) -> Any:
        w = _wizard()
        if controller.session is not None and not controller.session.ended:
            raise HTTPException(409, "a run is going: stop it first")
        try:
            w.start(body.steps, body.views, body.extrinsics)
        except WizardError as err:
            raise HTTPException(409, str(err)) from err
        except ValueError as err:
            raise HTTPException(422, str(err)) from err
        return _clean(w.status())

    @app.post("/api/calibrate/stop")
    def wizard_stop() -> Any:
        return {"stopping": _wizard().stop(), **_clean(_wizard().status())}

    @app.post("/api/calibrate/answer")
    def wizard_answer(body: WizardAnswer) -> Any:
        """The person's answer to the wizard's question (an arm's wizard asks them)."""
        w = _wizard()
        try:
            w.answer(body.seq, body.text)
        except ValueError as err:
            raise HTTPException(409, str(err)) from err
        return _clean(w.status())

    @app.post("/api/calibrate/drop")
    def wizard_drop(body: DropView) -> Any:
        """Drop a view of a step's result (an intrinsics view, a hand-eye or marker pose):
        the result computed again without it, the file rewritten; 404 naming a view the
        calibration does not use, 409 while the wizard runs or when the view cannot be
        dropped (too few left: the minimum named), 422 naming a step without views."""
        w = _wizard()
        try:
            dropped = w.drop(body.view, body.step)
        except NoSuchView as err:
            raise HTTPException(404, str(err)) from err
        except (WizardError, DropRefused) as err:
            raise HTTPException(409, str(err)) from err
        except ValueError as err:
            raise HTTPException(422, str(err)) from err
        return {"dropped": _clean(dropped.to_dict()), **_clean(w.status())}

    @app.post("/api/calibrate/redo")
    def wizard_redo(body: RedoStep) -> Any:
        """Run one step of the last calibration again, into its file; 422 naming an unknown
        step, 409 while the wizard (or a run) is going or before a calibration."""
        w = _wizard()
        if controller.session is not None and not controller.session.ended:
            raise HTTPException(409, "a run is going: stop it first")
        try:
            w.redo(body.step)
        except WizardError as err:
            raise HTTPException(409, str(err)) from err
        except ValueError as err:
            raise HTTPException(422, str(err)) from err
        return _clean(w.status())

    @app.get("/api/calibrate/views/{name}")
    def wizard_view(name: str) -> FileResponse:
        """A view the wizard saved with its detections drawn (a name its status lists)."""
        session = _wizard().session
        saved = {} if session is None else {p.name: p for p in session.album.pictures()}
        if name not in saved:
            raise HTTPException(404, f"no saved view {name!r}")
        return FileResponse(saved[name], media_type="image/jpeg")

    @app.get("/api/calibrate/frame.jpg")
    def wizard_frame() -> Response:
        """The newest frame the wizard was given, the board it looks for drawn where found."""
        session = _wizard().session
        env = None if session is None else session.env
        fr = None if env is None else env.latest.get()
        if fr is None:
            raise HTTPException(404, "no frame yet")
        return Response(encode_jpeg(draw_wizard_view(fr)), media_type="image/jpeg",
                        headers={"X-Frame-Seq": str(fr.seq)})

    # -- recordings -------------------------------------------------------------------------

    def _recording(fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except recordings.RecordingNotFound as err:
            raise HTTPException(404, str(err)) from err
        except RecordingError as err:
            raise HTTPException(422, str(err)) from err

    @app.get("/api/recordings")
    def recording_list() -> Any:
        return _clean(recordings.list_recordings(root))

    @app.get("/api/recordings/{name:path}/episodes/{index}/plot.png")
    def episode_plot(name: str, index: int) -> Response:
        from hil.app.plots import PlotError

        try:
            png = _recording(lambda: recordings.episode_plot_png(root, name, index))
        except ModuleNotFoundError as err:
            raise HTTPException(501, f"plots need matplotlib: pip install "
                                     f"'fkdrl-hil[plot]' ({err.name} is not installed)") from err
        except PlotError as err:  # the episode cannot be drawn (no ticks): say why
            raise HTTPException(422, f"episode {index} not plotted: {err}") from err
        return Response(png, media_type="image/png")

    @app.get("/api/recordings/{name:path}/diagnose")
    def recording_diagnosis(name: str) -> Any:
        return _recording(lambda: recordings.diagnosis(root, name))

    @app.get("/api/recordings/{name:path}")
    def recording(name: str) -> Any:
        return _recording(lambda: recordings.recording_summary(root, name))

    return app
