"""The rig's I/O as one small protocol (``RigIO``), and the loader of its drivers.

The source node and the in-process runner drive a rig only through ``RigIO``: per sample k
they read its sensors, write the phase currents the controller answered with, and let its time
run to the next sample; the watchdog (``nodes.lockstep.watchdog_due``) puts it in its safe
state. The simulator is one driver (``sim``, ``nodes.sim_rig.SimRig``); a lab's DAQ driver
(Comedi, NI-DAQmx) is another, installed by its own package under the entry-point group
``positioner.rigs``::

    [project.entry-points."positioner.rigs"]
    mylab = "mylab_rig:MyLabRig"

and chosen with ``--rig-driver mylab`` (the run config's ``run.rig_driver``). A driver not
packaged yet is named by its import path, ``--rig-driver mylab_rig:MyLabRig``. A driver is
a class (or any callable) taking a :class:`RigSetup` and returning a ``RigIO``.

This module imports neither numba nor the simulator: the launcher checks a driver's name
(``check_driver``) without loading it.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["DEFAULT_DRIVER", "GROUP", "Closing", "Placing", "Reading", "RigFactory", "RigIO",
           "RigSetup", "check_driver", "close_rig", "drivers", "load_driver", "open_rig"]

GROUP = "positioner.rigs"  # the entry-point group of rig drivers
DEFAULT_DRIVER = "sim"


@dataclass(frozen=True)
class RigSetup:
    """What a driver is opened with: the run's seeds (a simulator's noise and build; a lab rig
    may ignore them), the pose the first experiment starts from, and the sample period."""

    seed: int = 0
    stage_seed: int = 0
    start_pose: tuple[float, ...] = (0.0,) * 6  # x, y, z (m), theta, phi, psi (rad)
    period_ns: int = 1_000_000


@dataclass(frozen=True)
class Reading:
    """The sensors of one sample: six Hall voltages (A_x, A_y, B_x, B_y, C_x, C_y, V, as read
    by the A/D), three laser distances (m); a simulator's truth (pose, twist), None on a lab
    rig."""

    hall_v: np.ndarray
    laser_m: np.ndarray
    pose: np.ndarray | None = None
    twist: np.ndarray | None = None


@runtime_checkable
class RigIO(Protocol):
    """A rig as the source drives it, on the sample clock (ns from the run's stamp 0).

    Per sample k the source calls ``read(k, t_k)``, then ``write`` when (and if) the command
    arrives, then ``advance(t_k+1)``. ``safe_state`` drops the currents (the watchdog, a stop,
    the pause between two experiments); the next ``write`` drives the stage again."""

    truth: bool  # whether readings carry the true pose and twist (a simulator's do)

    def read(self, k: int, t_ns: int) -> Reading:
        """The sensors of sample k, due at ``t_ns`` (the time ``advance`` ran the rig to)."""
        ...

    def write(self, currents: np.ndarray, at_ns: int) -> None:
        """Nine phase currents (A, finite: the source checked them), reaching the armatures at
        ``at_ns`` (>= the sample's time); the D/A holds them until the next write. A lab rig
        writes them now (``at_ns`` is the loop's clock at their arrival)."""
        ...

    def safe_state(self) -> None:
        """Zero currents now (the platen settles on its air bearings), held until the next
        write."""
        ...

    def advance(self, t_ns: int) -> None:
        """Let the rig's time run to ``t_ns``, the next sample's: a simulator integrates its
        plant there; a lab rig returns at once (its physics does not wait, and the realtime
        loop paces the samples)."""
        ...


@runtime_checkable
class Placing(Protocol):
    """Optional: a rig that can start an experiment at a pose (a simulator places the platen
    there at rest). A rig without it starts the next experiment of a suite where the last one
    left the platen, after the pause between them with its currents at zero."""

    def place(self, pose: np.ndarray, t_ns: int) -> None:
        ...


@runtime_checkable
class Closing(Protocol):
    """Optional: a rig that holds a device, released when the run ends."""

    def close(self) -> None:
        ...


RigFactory = Callable[[RigSetup], RigIO]


def drivers() -> dict[str, EntryPoint]:
    """The installed drivers: name -> entry point (not loaded)."""
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def _refused(name: str, why: str) -> ValueError:
    names = ", ".join(sorted(drivers())) or "none"
    return ValueError(f"rig driver {name!r}: {why} (installed: {names}; or give a "
                      f"module:Class path)")


def check_driver(name: str) -> str:
    """``name`` if it names an installed driver, or a ``module:Class`` path whose module can
    be found; otherwise a one-line ValueError listing the installed drivers. Nothing is
    imported but the module's parent packages."""
    if ":" in name:  # module:Class
        module = name.split(":", 1)[0]
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            raise _refused(name, f"no module {module}")
        return name
    if name not in drivers():
        raise _refused(name, "not installed")
    return name


def load_driver(name: str) -> RigFactory:
    """The driver's factory, imported (an entry point's object, or a ``module:Class``)."""
    check_driver(name)
    try:
        if ":" in name:
            module, attr = name.split(":", 1)
            factory = getattr(importlib.import_module(module), attr)
        else:
            factory = drivers()[name].load()
    except (ImportError, AttributeError) as e:
        raise _refused(name, f"cannot load it: {e}") from None
    if not callable(factory):
        raise _refused(name, "is not a class or a callable")
    loaded: RigFactory = factory
    return loaded


def open_rig(name: str, setup: RigSetup) -> RigIO:
    """The rig of driver ``name``, opened for a run."""
    rig = load_driver(name)(setup)
    if not isinstance(rig, RigIO):
        missing = [m for m in ("truth", "read", "write", "safe_state", "advance")
                   if not hasattr(rig, m)]
        raise _refused(name, f"its rig lacks {', '.join(missing)}")
    return rig


def close_rig(rig: RigIO) -> None:
    """The end of a run: the rig's currents to zero, and its device released if it holds
    one."""
    try:
        rig.safe_state()
    finally:
        if isinstance(rig, Closing):
            rig.close()
