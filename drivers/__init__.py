"""DSP/DAQ drivers for the MBC500's BNC I/O, chosen by name like python-can's ``can.Bus``.

>>> from drivers import open_driver
>>> with open_driver("sim", mode="lockstep") as drv:     # or "serial" / "can"
...     drv.read(sample, 0.01); drv.write(cmd)

``open_driver(kind, **config)`` constructs *and opens* the driver (``open()`` is idempotent, so
``drv.open()`` afterwards is harmless); :func:`make_driver` constructs without opening.

Finding a driver by name, as python-can finds its interfaces: the built-in ``serial`` and
``can`` (:data:`BUILTIN`), then the ``ambalance.drivers`` entry-point group, where a package
registers ``name = "module:Class"`` (pyproject.toml: ``sim = "hil_sim.simdriver:SimDriver"``,
the embedded simulated rig, which lives with the plant).  The backends are imported lazily, so
``import drivers`` pulls in neither pyserial, python-can nor the plant.

Owns the driver contract (``drivers.base``), the wire protocol and the sample layout.  Imports
nothing of ours outside this package: never ``lms_core``, ``daemon`` nor ``hil_sim``
(tests/unit/test_layering.py).
"""

from __future__ import annotations

import importlib
from importlib import metadata

from drivers.base import Driver, DriverConfigError, DriverError

#: the drivers of this package: kind -> "module:Class"
BUILTIN: dict[str, str] = {
    "serial": "drivers.serialport:SerialDriver",
    "can": "drivers.canbus:CanDriver",
}
#: the entry-point group other packages register their drivers in
ENTRY_POINT_GROUP = "ambalance.drivers"


def registry() -> dict[str, str]:
    """Every driver kind -> ``"module:Class"``: :data:`BUILTIN` and the entry points (read
    from the installed distributions' metadata each call; a built-in name wins).  Not RT."""
    out = {ep.name: ep.value for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    out.update(BUILTIN)
    return out


def kinds() -> list[str]:
    """The driver names :func:`open_driver` knows, sorted."""
    return sorted(registry())


def driver_class(kind: str) -> type[Driver]:
    """The driver class registered under ``kind`` (imports its module).  Not RT."""
    reg = registry()
    try:
        target = reg[kind]
    except (KeyError, TypeError):
        hint = ("" if "sim" in reg else f" (the simulated rig registers 'sim' through the "
                f"{ENTRY_POINT_GROUP!r} entry points: install the package, `make venv`)")
        raise DriverConfigError(
            f"unknown driver kind {kind!r}: expected one of {', '.join(sorted(reg))}{hint}") from None
    mod, _, cls = target.partition(":")
    return getattr(importlib.import_module(mod), cls)


def make_driver(kind: str, **config) -> Driver:
    """Construct the ``kind`` driver from ``config`` (not opened).  A keyword the driver does
    not take is refused with :meth:`Driver.check_keys`'s message.  Not RT-safe."""
    cls = driver_class(kind)
    cls.check_keys(config, code=True)
    return cls(**config)


def open_driver(kind: str, **config) -> Driver:
    """Construct and open the ``kind`` driver.  Usable as a context manager.  Not RT-safe."""
    drv = make_driver(kind, **config)
    drv.open()
    return drv


__all__ = ["BUILTIN", "Driver", "DriverConfigError", "DriverError", "ENTRY_POINT_GROUP",
           "driver_class", "kinds", "make_driver", "open_driver", "registry"]
