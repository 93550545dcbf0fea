"""A process's main loop ends after its stop, even when a task swallows its cancel."""

from __future__ import annotations

import asyncio

import pytest

from fleettrack.runtime import run_until_stopped

pytestmark = pytest.mark.io


def test_a_task_that_swallows_one_cancel_still_ends() -> None:
    swallowed: list[int] = []

    async def stubborn() -> None:
        while True:
            try:
                await asyncio.sleep(10)
            except asyncio.CancelledError:
                if not swallowed:  # as a library timeout racing with a cancel can do
                    swallowed.append(1)
                    asyncio.current_task().uncancel()  # type: ignore[union-attr]
                    continue
                raise

    async def main() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(0.05, stop.set)
        async with asyncio.timeout(10):
            await run_until_stopped(
                stop, {"stubborn": stubborn, "plain": lambda: asyncio.sleep(60)})

    asyncio.run(main())
    assert swallowed == [1]
