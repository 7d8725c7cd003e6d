"""Following the twin's committed state by version, for services that mirror it (render workers, the oracle).

``StateFollower`` subscribes to ``ag/<cell>/twin/*/state``, fetches the scene from the twin when a publication names
a scene it does not hold, keeps the last few states by version, and lets a request wait briefly for the version it
names. A version it does not hold after the wait is refused (``StaleStateError``): never an image or a score of the
wrong state.
"""

from __future__ import annotations

import asyncio
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable

from shared import keys
from shared.bus import Bus
from shared.errors import BusError, StaleStateError
from shared.messages import SceneRequest, SceneSpec, TwinState

SceneHook = Callable[[SceneSpec], Awaitable[None]]
StateHook = Callable[[TwinState], Awaitable[None]]


async def _noop(_: object) -> None:
    return None


class StateFollower:
    def __init__(
        self,
        bus: Bus,
        *,
        wait_s: float,
        timeout_s: float,
        on_scene: SceneHook = _noop,
        on_state: StateHook = _noop,
        keep: int = 16,
    ) -> None:
        self.bus = bus
        self.wait_s = wait_s
        self.timeout_s = timeout_s
        self._on_scene = on_scene
        self._on_state = on_state
        self._keep = keep
        self.scene: SceneSpec | None = None
        self.scene_id: str | None = None
        self.states: OrderedDict[int, TwinState] = OrderedDict()
        self._lock = asyncio.Lock()
        self._changed = asyncio.Condition()
        self.last_error = ""

    def start(self) -> None:
        self.bus.subscribe(f"ag/{self.bus.cell}/twin/*/state", TwinState, self._on_publication)

    @property
    def latest(self) -> TwinState | None:
        return next(reversed(self.states.values())) if self.states else None

    async def _on_publication(self, _key: str, state: TwinState) -> None:
        try:
            async with self._lock:
                if state.scene_id != self.scene_id:
                    await self._pull()
                else:
                    await self._accept(state)
        except BusError as exc:
            # The twin went away between publishing and our scene query: the next request pulls again.
            self.last_error = str(exc)
        async with self._changed:
            self._changed.notify_all()

    async def _accept(self, state: TwinState) -> None:
        latest = self.latest
        if latest is not None and state.version <= latest.version:
            return  # out-of-order or repeated publication
        self.states[state.version] = state
        while len(self.states) > self._keep:
            self.states.popitem(last=False)
        await self._on_state(state)

    async def _pull(self) -> None:
        """Fetch the twin's scene and current state (a new episode, or publications this process missed)."""
        reply = await self.bus.request(
            keys.TWIN_SCENE.any_instance(self.bus.cell),
            keys.TWIN_SCENE,
            SceneRequest(),
            timeout=self.timeout_s,
        )
        if reply.scene is None or reply.state is None:
            return
        if reply.state.scene_id != self.scene_id:
            self.scene = reply.scene
            self.scene_id = reply.state.scene_id
            self.states.clear()
            await self._on_scene(reply.scene)
        await self._accept(reply.state)

    async def get(self, version: int, episode_id: str) -> tuple[SceneSpec, TwinState]:
        """The scene and the state of ``version``, waiting up to ``wait_s`` for it to arrive."""
        if version not in self.states:
            await self._wait_for(version)
        state = self.states.get(version)
        if state is None or self.scene is None:
            held = self.latest.version if self.latest else None
            raise StaleStateError(f"this process holds state v{held}, not the requested v{version}")
        if state.episode_id != episode_id:
            raise StaleStateError(
                f"state v{version} belongs to episode {state.episode_id!r}, not {episode_id!r}"
            )
        return self.scene, state

    async def _wait_for(self, version: int) -> None:
        deadline = time.monotonic() + self.wait_s
        async with self._changed:
            while version not in self.states and (self.latest is None or self.latest.version < version):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                try:
                    await asyncio.wait_for(self._changed.wait(), remaining)
                except TimeoutError:
                    break
        if version not in self.states and (self.latest is None or self.latest.version < version):
            async with self._lock:
                await self._pull()
