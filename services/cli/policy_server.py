"""``ag policy-server``: a protocol test server for ``[[policies]]``: not a model, a scripted policy.

    ag policy-server --protocol openpi|openvla --target X,Y,Z [--host 127.0.0.1] [--port 8000] \\
        [--step 0.02] [--horizon 5] [--state-key observation/state]

It speaks the wire protocol of openpi's websocket policy server (metadata frame on connect, msgpack-numpy
observations, ``{"actions": (H, 7)}`` answers, the traceback as a text frame when inference raises) or of OpenVLA's
``POST /act`` (json-numpy; one 7-D action, or with ``--horizon`` > 1 a list of them as OpenVLA-OFT answers), so that
``ag bench tasks --variants full,policy:<name>`` can be run and checked without a GPU. Its "policy" reads the TCP
position from the observation's state (the first three values of ``--state-key``: configure that key as
``["tcp", ...]``) and answers EE deltas of at most ``--step`` metres toward ``--target`` (robot base frame), with no
rotation and the gripper value 0. It solves no task; pointed into the table it shows the filter refusing a policy.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import socket
import sys
import time
import traceback
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import uvicorn
import websockets
from fastapi import FastAPI, Request
from fastapi.responses import Response
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.frames import CloseCode
from websockets.http11 import Request as WsRequest
from websockets.http11 import Response as WsResponse

from services.cli.common import EXIT_OK, run, tool_parser
from services.control.policy_clients import dumps_json_numpy, loads_json_numpy, pack_msgpack, unpack_msgpack
from shared.errors import ConfigError

# What a test server answers an observation with: openpi, a dict holding "actions"; OpenVLA, the action(s).
Handler = Callable[[dict[str, Any]], Awaitable[Any]]


class ScriptedPolicy:
    """EE deltas toward a fixed target in the robot base frame, from the TCP the observation's state holds."""

    def __init__(
        self, target: tuple[float, float, float], step: float, horizon: int, state_key: str, openpi: bool
    ) -> None:
        self.target = np.array(target, dtype=np.float64)
        self.step, self.horizon, self.state_key, self.openpi = step, horizon, state_key, openpi
        self.calls = 0

    async def __call__(self, observation: dict[str, Any]) -> Any:
        self.calls += 1
        if self.state_key not in observation:
            raise KeyError(f"the observation has no {self.state_key!r} (keys: {sorted(observation)})")
        position = np.asarray(observation[self.state_key], dtype=np.float64)[:3]
        actions = []
        for _ in range(self.horizon):
            delta = self.target - position
            distance = float(np.linalg.norm(delta))
            if distance > self.step:
                delta *= self.step / distance
            position = position + delta
            actions.append(np.concatenate([delta, np.zeros(4)]).astype(np.float32))
        if self.openpi:
            return {"actions": np.stack(actions)}
        return actions[0] if self.horizon == 1 else actions


class OpenPIProtocolServer:
    """openpi's ``WebsocketPolicyServer`` wire behaviour around ``handler``; ``api_key``: demand that header."""

    def __init__(
        self,
        handler: Handler,
        host: str = "127.0.0.1",
        port: int = 0,
        metadata: dict[str, Any] | None = None,
        api_key: str | None = None,
    ) -> None:
        self.handler, self.host, self.port = handler, host, port
        self.metadata = (
            metadata if metadata is not None else {"server": "ag policy-server (scripted, not a model)"}
        )
        self.api_key = api_key
        self.headers: list[dict[str, str]] = []  # each connection's request headers, for the tests
        self.observations: list[dict[str, Any]] = []
        self._server: Server | None = None

    async def start(self) -> None:
        self._server = await serve(
            self._connection,
            self.host,
            self.port,
            compression=None,
            max_size=None,
            process_request=self._http,
        )
        self.port = self._server.sockets[0].getsockname()[1] if self.port == 0 else self.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _http(self, connection: ServerConnection, request: WsRequest) -> WsResponse | None:
        self.headers.append({k.lower(): v for k, v in request.headers.raw_items()})
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None and request.headers.get("Authorization") != f"Api-Key {self.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid Api-Key is required\n")
        return None

    async def _connection(self, websocket: ServerConnection) -> None:
        await websocket.send(pack_msgpack(self.metadata))
        while True:
            try:
                observation = unpack_msgpack(await websocket.recv())
                self.observations.append(observation)
                started = time.monotonic()
                answer = await self.handler(observation)
                if isinstance(answer, dict):
                    answer = {**answer, "server_timing": {"infer_ms": (time.monotonic() - started) * 1000}}
                await websocket.send(pack_msgpack(answer))
            except websockets.ConnectionClosed:
                return
            except Exception:
                # As openpi's server: the traceback as a text frame, then close with "internal error".
                await websocket.send(traceback.format_exc())
                await websocket.close(CloseCode.INTERNAL_ERROR, "Internal server error")
                return

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()


class _Quiet(uvicorn.Server):
    def install_signal_handlers(self) -> None:  # the caller owns Ctrl+C
        pass


class OpenVLAProtocolServer:
    """OpenVLA's ``vla-scripts/deploy.py`` wire behaviour (FastAPI ``POST /act``, json-numpy) around ``handler``."""

    def __init__(self, handler: Handler, host: str = "127.0.0.1", port: int = 0) -> None:
        self.handler, self.host = handler, host
        self.payloads: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self._socket = socket.create_server((host, port))
        self.port = self._socket.getsockname()[1]
        app = FastAPI()
        app.post("/act")(self._act)
        self._server = _Quiet(uvicorn.Config(app, log_level="warning", lifespan="off", access_log=False))
        self._task: asyncio.Task[None] | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/act"

    async def _act(self, request: Request) -> Response:
        self.headers.append(dict(request.headers))
        try:
            payload = loads_json_numpy(await request.body())
            if "encoded" in payload:  # deploy.py's double-encoded form, answered in kind
                payload = loads_json_numpy(payload["encoded"])
                self.payloads.append(payload)
                text = dumps_json_numpy(dumps_json_numpy(await self.handler(payload)))
            else:
                self.payloads.append(payload)
                text = dumps_json_numpy(await self.handler(payload))
        except Exception:  # deploy.py logs the traceback and answers the JSON string "error"
            traceback.print_exc(file=sys.stderr)
            text = '"error"'
        return Response(content=text, media_type="application/json")

    async def start(self) -> None:
        self._task = asyncio.create_task(self._server.serve(sockets=[self._socket]))
        while not self._server.started:
            if self._task.done():
                self._task.result()
            await asyncio.sleep(0.01)

    async def stop(self) -> None:
        self._server.should_exit = True
        if self._task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self._socket.close()


def _target(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--target: {text!r} is not X,Y,Z in metres") from None
    if len(values) != 3:
        raise ConfigError(f"--target: {text!r} needs three values X,Y,Z")
    return values  # type: ignore[return-value]


def main(argv: list[str], prog: str = "ag policy-server") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("--protocol", choices=("openpi", "openvla"), required=True)
    parser.add_argument("--target", required=True, help="X,Y,Z in the robot base frame, metres")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--step", type=float, default=0.02, help="largest move per action, metres")
    parser.add_argument("--horizon", type=int, default=5, help="actions per answer")
    parser.add_argument(
        "--state-key", default="observation/state", help="the observation key holding the TCP"
    )
    args = parser.parse_args(argv)
    if args.step <= 0 or args.horizon < 1:
        parser.error("--step must be > 0 and --horizon >= 1")

    def body() -> int:
        policy = ScriptedPolicy(
            _target(args.target), args.step, args.horizon, args.state_key, args.protocol == "openpi"
        )

        async def serve_forever() -> None:
            server: OpenPIProtocolServer | OpenVLAProtocolServer
            if args.protocol == "openpi":
                server = OpenPIProtocolServer(policy, args.host, args.port)
            else:
                server = OpenVLAProtocolServer(policy, args.host, args.port)
            await server.start()
            print(
                f"{prog}: {args.protocol} protocol test server (scripted, not a model) at {server.url}",
                file=sys.stderr,
                flush=True,
            )
            try:
                await asyncio.Event().wait()
            finally:
                await server.stop()

        asyncio.run(serve_forever())
        return EXIT_OK

    return run(prog, body)
