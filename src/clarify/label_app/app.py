"""The labelling web app (FastAPI): one static page and a small JSON API over a :class:`LabelSession`.

Routes (every one checks the token when the app has one; POST bodies must be JSON):

- ``GET /`` and ``GET /app.js``: the page (plain HTML and JavaScript, no build step);
- ``GET /api/state?labeler=NAME``: the phase, the instructions, progress, and the query to show;
- ``POST /api/answer`` ``{labeler, batch, query, start0, start1, answer, seconds}``: one answer to the pair
  shown (``start0``/``start1`` are the segments the page displayed, checked against the query);
- ``POST /api/undo`` ``{labeler, batch}``, ``POST /api/submit`` ``{labeler, batch}``;
- ``GET /videos/<start>.mp4``: a cached segment video (only segments some query shows).

Refusals are 4xx JSON ``{"error": "one line"}``: 401 without the right token, 400 for a Host header
that is not the loopback address on a loopback bind (DNS rebinding), 415 for a body that is not
JSON, 422 for malformed input (an answer outside left/right/cant_tell, a bad labeler name), 404
for an unknown query or video, 409 for a stale batch, a query other than the one on screen, a pair that is
not the query's, or an answer already given.
"""

from __future__ import annotations

import re
import secrets
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import quote

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from clarify.label_app.session import LabelSession, RequestError

STATIC = Path(__file__).with_name("static")
LABELER_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$"
VIDEO_NAME = re.compile(r"([0-9]{1,18})\.mp4")
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1", "[::1]"})

Labeler = Annotated[str, StringConstraints(pattern=LABELER_PATTERN)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    labeler: Labeler
    batch: int


class AnswerBody(_Body):
    query: int
    start0: int
    start1: int
    answer: Literal["left", "right", "cant_tell"]
    seconds: float | None = Field(default=None, ge=0, le=86400)


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _one_line(error: RequestValidationError) -> str:
    parts = []
    for item in error.errors():
        loc = tuple(item.get("loc", ()))
        where = ".".join(str(p) for p in (loc[1:] if loc[:1] in (("body",), ("query",), ("path",)) else loc))
        parts.append(f"{where or 'body'}: {item.get('msg', 'invalid')}")
    return "; ".join(parts)


def create_app(session: LabelSession, token: str | None = None, allowed_hosts: frozenset[str] | None = None) -> FastAPI:
    """The app over ``session``; ``token``: required on every request; ``allowed_hosts``: Host names accepted
    (None: any)."""
    app = FastAPI(title="clarify labelling", docs_url=None, redoc_url=None, openapi_url=None)
    token_suffix = f"?token={quote(token)}" if token else ""

    @app.middleware("http")
    async def guard(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        if allowed_hosts is not None:
            host = request.headers.get("host", "")
            name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
            if name not in allowed_hosts:
                return _error(400, f"unexpected Host header {host!r}: open the page at 127.0.0.1")
        if token is not None:
            given = request.query_params.get("token", "")
            header = request.headers.get("authorization", "")
            if header.lower().startswith("bearer "):
                given = header[7:]
            if not secrets.compare_digest(given.encode(), token.encode()):
                return _error(401, "missing or wrong token: open the URL the server printed")
        if request.method == "POST" and request.headers.get("content-type", "").split(";")[0].strip() != (
                "application/json"):
            return _error(415, "the body must be JSON (Content-Type: application/json)")
        response = await call_next(request)
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers["Cache-Control"] = response.headers.get("Cache-Control", "no-store")
        return response

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, error: RequestValidationError) -> JSONResponse:
        return _error(422, _one_line(error))

    @app.exception_handler(RequestError)
    async def refused(request: Request, error: RequestError) -> JSONResponse:
        return _error(error.status, error.message)

    @app.get("/", response_class=HTMLResponse)
    def page() -> HTMLResponse:
        html = (STATIC / "index.html").read_text().replace("{{TOKEN_QUERY}}", token_suffix)
        return HTMLResponse(html, headers={
            "Content-Security-Policy": "default-src 'self'; style-src 'self' 'unsafe-inline'; frame-ancestors 'none'",
        })

    @app.get("/app.js")
    def script() -> Response:
        return Response((STATIC / "app.js").read_text(), media_type="text/javascript")

    @app.get("/api/state")
    def state(labeler: Annotated[str, Query(pattern=LABELER_PATTERN)]) -> dict:
        return session.state(labeler, token_suffix)

    # Plain (sync) handlers: FastAPI runs them in its thread pool, the session serialises them.
    @app.post("/api/answer")
    def answer(body: AnswerBody) -> dict:
        return session.answer(body.labeler, body.batch, body.query, body.start0, body.start1, body.answer,
                              body.seconds)

    @app.post("/api/undo")
    def undo(body: _Body) -> dict:
        return session.undo(body.labeler, body.batch)

    @app.post("/api/submit")
    def submit(body: _Body) -> dict:
        return session.submit(body.labeler, body.batch)

    @app.get("/videos/{name}")
    def video(name: str) -> FileResponse:
        found = VIDEO_NAME.fullmatch(name)  # ASCII digits only: str.isdigit() also takes "²", which int() refuses
        if found is None:
            raise RequestError(404, f"no video {name!r}")
        return FileResponse(session.video(int(found.group(1))), media_type="video/mp4",
                            headers={"Cache-Control": "private, max-age=86400, immutable"})

    return app
