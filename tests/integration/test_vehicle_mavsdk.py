"""MAVSDK (4.x ctypes binding, no mavsdk_server) against a real `mavswarm vehicle`.

MAVSDK reaches the vehicle either way round:
- ``udpout://127.0.0.1:PORT``: MAVSDK sends its GCS heartbeats to the vehicle's port and the
  vehicle answers the address they come from (the normal case, like QGroundControl's
  "UDP target host");
- ``udpin://127.0.0.1:P`` with ``mavswarm vehicle --out 127.0.0.1:P``: the vehicle pushes.

MAVSDK calls a vehicle healthy (``health_all_ok``) from SYS_STATUS's sensor bits (PREARM_CHECK
is "armable") and HOME_POSITION; it names the flight mode from PX4's custom_mode.
"""

from __future__ import annotations

import asyncio

import pytest

from tests.procs import VehicleProc, free_udp_port

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState  # noqa: E402

pytestmark = pytest.mark.integration

SYSID = 4
TIMEOUT_S = 30.0


async def first(gen, pred=lambda v: True, timeout_s: float = TIMEOUT_S):
    """The first item of an async stream that satisfies ``pred`` (TimeoutError otherwise)."""
    async def scan():
        async for v in gen:
            if pred(v):
                return v
    return await asyncio.wait_for(scan(), timeout_s)


async def connected_system(sdk: Mavsdk, url: str):
    await sdk.add_any_connection(url)
    system = await sdk.first_autopilot(timeout_s=TIMEOUT_S)
    assert system is not None, f"MAVSDK found no autopilot on {url}"
    assert await system.get_system_id() == SYSID
    return system


def ground_station() -> Mavsdk:
    return Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))


def test_mavsdk_discovers_reads_arms_takes_off_lands_disarms():
    async def scenario(port: int) -> None:
        async with ground_station() as sdk:
            system = await connected_system(sdk, f"udpout://127.0.0.1:{port}")
            tel, act = TelemetryAsync(system), ActionAsync(system)
            pos = await first(tel.subscribe_position())
            assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-6)
            assert pos.absolute_altitude_m == pytest.approx(488.0, abs=0.01)
            assert await first(tel.subscribe_flight_mode()) == FlightMode.HOLD
            health = await first(tel.subscribe_health(), lambda h: h.is_home_position_ok and h.is_armable)
            assert health.is_global_position_ok and health.is_local_position_ok
            assert await act.get_takeoff_altitude() == pytest.approx(2.0)  # param MIS_TAKEOFF_ALT
            await act.set_takeoff_altitude(1.5)
            await act.arm()
            assert await first(tel.subscribe_armed(), lambda a: a)
            await act.takeoff()
            await first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 1.35)
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            await act.land()
            await first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND)
            await act.disarm()
            assert await first(tel.subscribe_armed(), lambda a: not a) is False

    with VehicleProc(SYSID, speedup=1.0) as v:
        asyncio.run(scenario(v.port))
        assert v.stop() == 0, v.logs()


def test_mavsdk_udpin_with_vehicle_out():
    async def scenario(listen_port: int) -> None:
        async with ground_station() as sdk:
            system = await connected_system(sdk, f"udpin://127.0.0.1:{listen_port}")
            tel, act = TelemetryAsync(system), ActionAsync(system)
            assert await first(tel.subscribe_flight_mode()) == FlightMode.HOLD
            await act.arm()
            assert await first(tel.subscribe_armed(), lambda a: a)
            await act.disarm()
            assert await first(tel.subscribe_armed(), lambda a: not a) is False

    listen = free_udp_port()
    with VehicleProc(SYSID, speedup=1.0, extra=["--out", f"127.0.0.1:{listen}"]) as v:
        asyncio.run(scenario(listen))
        assert v.stop() == 0, v.logs()
