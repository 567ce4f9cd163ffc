"""The HTTP app of the operator view (FastAPI): the page, the JSON API, server-sent events, the
preview as JPEG and MJPEG, and the operator actions (POST only, bearer token).

    GET  /                       the page (static files shipped in the package)
    GET  /api/cell               {cell_id, paused, agents: {vision, robot}, calibration, alarms}
    GET  /api/jobs               newest first: {job_id, delivery_id, state, step, reason, cycle_s,
                                 stamp_ns, attempt, picture (URL or null), label, created_ns}
    GET  /api/jobs/{job_id}/picture.jpg
    GET  /api/robot              the latest RobotState (404 until one came)
    GET  /api/detections         the latest DetectionFrame (404 until one came)
    GET  /api/stats              jobs per hour, success rate, mean cycle time, the cycle plot's points
    GET  /preview.jpg            the latest annotated preview (404 until one came)
    GET  /preview.mjpg           the preview stream (multipart/x-mixed-replace)
    GET  /api/events             server-sent events: snapshot, then robot, detections, preview,
                                 job, jobs, alarm, cell, stats
    POST /api/actions/pause | /resume | /retry/{delivery_id} | /ack/{alarm_id} | /unlock-protective-stop
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import re
from collections.abc import AsyncIterator, Callable
from importlib import resources
from typing import Any

from fastapi import Body, Depends, FastAPI, HTTPException, Path
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from agent.operator.actions import RobotLink
from agent.operator.auth import Auth
from agent.operator.cache import CellView
from agent.operator.hub import CLOSE, EventHub, to_json
from schemas.base import KEY_CHUNK_PATTERN
from schemas.operator import ACK, PAUSE, RESUME, RETRY, UNLOCK_PROTECTIVE_STOP

log = logging.getLogger(__name__)

STATIC = resources.files("agent.operator") / "static"
KEEPALIVE_S = 15.0
PICTURE_CACHE = 64
BOUNDARY = "frame"
_WHO = re.compile(r"[^A-Za-z0-9_.\-]")


def _who(body: dict[str, Any] | None, default: str) -> tuple[str, str | None]:
    body = body or {}
    who = _WHO.sub("-", str(body.get("who") or default))[:64].strip("-") or default
    note = body.get("note")
    note = str(note)[:200] if note else None
    return who, note


def create_app(view: CellView, hub: EventHub, auth: Auth, link: RobotLink, *, identity: str = "operator",
               on_history_wanted: Callable[[], None] = lambda: None) -> FastAPI:
    pictures: collections.OrderedDict[tuple[str, int], bytes] = collections.OrderedDict()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub.bind(asyncio.get_running_loop())
        try:
            yield
        finally:
            hub.close_all()

    app = FastAPI(title="pickcell operator view", lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None)
    read = [Depends(auth.read)]
    act = [Depends(auth.action)]
    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(str(STATIC / "index.html"), headers={"Cache-Control": "no-cache"})

    @app.get("/api/cell", dependencies=read)
    def cell() -> dict[str, Any]:
        return view.cell_summary()

    @app.get("/api/jobs", dependencies=read)
    def jobs() -> list[dict[str, Any]]:
        return view.job_list()

    @app.get("/api/stats", dependencies=read)
    def stats() -> dict[str, Any]:
        return view.stats()

    def latest(msg: BaseModel | None, what: str) -> Response:
        if msg is None:
            raise HTTPException(404, f"no {what} received yet")
        return Response(msg.model_dump_json(), media_type="application/json")

    @app.get("/api/robot", dependencies=read)
    def robot() -> Response:
        return latest(view.robot, "RobotState")

    @app.get("/api/detections", dependencies=read)
    def detections() -> Response:
        return latest(view.detections, "DetectionFrame")

    @app.get("/api/jobs/{job_id}/picture.jpg", dependencies=read)
    def picture(job_id: str = Path(pattern=KEY_CHUNK_PATTERN, max_length=72)) -> Response:
        row = view.job(job_id)
        attempt = row["attempt"] if row else 1
        jpeg = pictures.get((job_id, attempt))
        if jpeg is None:
            jpeg = link.picture(job_id)
            if jpeg is None:
                raise HTTPException(404, f"no picture kept for {job_id}")
            pictures[(job_id, attempt)] = jpeg
            while len(pictures) > PICTURE_CACHE:
                pictures.popitem(last=False)
        return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=60"})

    @app.get("/preview.jpg", dependencies=read)
    def preview() -> Response:
        jpeg = view.preview
        if jpeg is None:
            raise HTTPException(404, "no preview received yet")
        return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    @app.get("/preview.mjpg", dependencies=read)
    async def preview_stream() -> StreamingResponse:
        sub = hub.subscribe(frozenset({"preview"}))

        def part(jpeg: bytes) -> bytes:
            return (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
                    + jpeg + b"\r\n")

        async def frames() -> AsyncIterator[bytes]:
            try:
                last = view.preview
                if last is not None:
                    yield part(last)
                async for _kind, _text in sub.events():
                    jpeg = view.preview
                    if jpeg is not None and jpeg is not last:
                        last = jpeg
                        yield part(jpeg)
            finally:
                hub.unsubscribe(sub)

        return StreamingResponse(frames(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                                 headers={"Cache-Control": "no-store"})

    @app.get("/api/events", dependencies=read)
    async def events() -> StreamingResponse:
        sub = hub.subscribe()

        async def stream() -> AsyncIterator[str]:
            try:
                yield f"retry: 2000\nevent: snapshot\ndata: {to_json(view.snapshot())}\n\n"
                while True:
                    try:
                        item = await asyncio.wait_for(sub.queue.get(), KEEPALIVE_S)
                    except TimeoutError:
                        yield ": keepalive\n\n"
                        continue
                    if item == CLOSE:
                        return
                    yield f"event: {item[0]}\ndata: {item[1]}\n\n"
            finally:
                hub.unsubscribe(sub)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    # -- actions

    def run(action: str, body: dict[str, Any] | None, target: str | None = None) -> JSONResponse:
        who, note = _who(body, identity)
        reply = link.act(action, who, target=target, note=note)
        if reply is None:
            log.error("operator %s: %s%s: no robot agent answered", who, action, f" {target}" if target else "")
            return JSONResponse({"ok": False, "action": action, "detail": "no robot agent answered (is it running, "
                                 "and may this view's identity ask it?)"}, status_code=504)
        log.warning("operator %s: %s%s -> %s: %s", who, action, f" {target}" if target else "",
                    "ok" if reply.ok else "refused", reply.detail)
        if reply.paused is not None:
            view.set_paused(reply.paused)
        return JSONResponse(reply.model_dump(mode="json"), status_code=200 if reply.ok else 409)

    @app.post("/api/actions/pause", dependencies=act)
    def pause(body: dict[str, Any] | None = Body(default=None)) -> JSONResponse:
        return run(PAUSE, body)

    @app.post("/api/actions/resume", dependencies=act)
    def resume(body: dict[str, Any] | None = Body(default=None)) -> JSONResponse:
        return run(RESUME, body)

    @app.post("/api/actions/retry/{delivery_id}", dependencies=act)
    def retry(delivery_id: str = Path(pattern=KEY_CHUNK_PATTERN, max_length=64),
              body: dict[str, Any] | None = Body(default=None)) -> JSONResponse:
        return run(RETRY, body, delivery_id)

    @app.post("/api/actions/ack/{alarm_id}", dependencies=act)
    def ack(alarm_id: str = Path(pattern=KEY_CHUNK_PATTERN, max_length=64),
            body: dict[str, Any] | None = Body(default=None)) -> JSONResponse:
        if view.alarms.find(alarm_id) is None:
            raise HTTPException(404, f"no alarm {alarm_id}")
        resp = run(ACK, body, alarm_id)
        if resp.status_code == 200:
            who, _ = _who(body, identity)
            view.ack(alarm_id, who)
        return resp

    @app.post("/api/actions/unlock-protective-stop", dependencies=act)
    def unlock(body: dict[str, Any] | None = Body(default=None)) -> JSONResponse:
        return run(UNLOCK_PROTECTIVE_STOP, body)

    app.state.view, app.state.hub = view, hub
    return app
