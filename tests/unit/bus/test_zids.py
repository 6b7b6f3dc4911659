"""The nodes' zids and the routers' egress rules (issue 16 item 6): a router sends the rig's
nodes every sample and drops for anyone else who falls behind (a stuck monitor)."""

from __future__ import annotations

import zenoh

from positioner.bus.zenoh_config import LOSSLESS_NODES, lossless_egress, node_zid, zenoh_config


def test_each_node_of_each_rig_has_its_own_zid_that_zenoh_takes() -> None:
    zids = {node_zid(rig, n) for rig in ("sim0", "lab1") for n in LOSSLESS_NODES}
    assert len(zids) == 2 * len(LOSSLESS_NODES)
    assert node_zid("sim0", "logger") == node_zid("sim0", "logger")  # known before it connects
    for z in zids:
        assert len(z) == 32 and z[0] != "0" and int(z, 16)
        zenoh_config("client", overrides={"id": z})  # a valid zenoh id (no leading 0)


def test_the_routers_rules_drop_for_everyone_then_block_for_the_nodes() -> None:
    drop, block = lossless_egress(["sim0"])
    assert drop["overwrite"] == {"congestion_control": "drop"} and "zids" not in drop
    assert block["overwrite"] == {"congestion_control": "block"}
    assert block["zids"] == [node_zid("sim0", n) for n in LOSSLESS_NODES]
    assert drop["flows"] == block["flows"] == ["egress"]
    cfg = zenoh_config("router", overrides={"qos/network": [drop, block]})
    assert isinstance(cfg, zenoh.Config)  # zenoh parses them
