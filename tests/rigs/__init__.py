"""Rig drivers from the tests folder (``nodes.rig.RigIO``), and their registration.

An entry point cannot be installed from the tests, so ``register`` writes what an installed
package would leave behind, a ``*.dist-info`` with an ``entry_points.txt`` in the
``positioner.rigs`` group, into a directory a test puts on ``sys.path`` (and on
``PYTHONPATH``, for the node processes of a Zenoh run): the loader then finds the driver by
its name, as it finds a lab's."""

from __future__ import annotations

from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]  # what makes ``rigs`` importable
DRIVERS = {"stage": "rigs.stage_rig:StageRig"}  # name -> module:Class


def register(where: Path) -> Path:
    """The test drivers as the entry points of a distribution in ``where``; returns it."""
    info = where / "positioner_test_rigs-0.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: positioner-test-rigs\n"
                                   "Version: 0\n")
    (info / "entry_points.txt").write_text(
        "[positioner.rigs]\n" + "".join(f"{k} = {v}\n" for k, v in DRIVERS.items()))
    return where
