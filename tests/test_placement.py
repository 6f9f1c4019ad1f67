"""Where each process runs, and at which address (orchestrator/placement.py), and the
certificate name it presents (orchestrator/access.py), from an inventory (contract/hosts.py)."""

from __future__ import annotations

import pytest

from formation.contract.hosts import Host, Inventory, parse_hosts
from formation.orchestrator.access import tls_name
from formation.orchestrator.placement import Placement

HOME = Host("lab1", "10.0.0.1", local=True)
LAB2 = Host("lab2", "10.0.0.2")
LAB3 = Host("lab3", "10.0.0.3", manual=True)
INVENTORY = Inventory(
    machines={"lab1": HOME, "lab2": LAB2, "lab3": LAB3},
    world="lab1",
    leader="lab2",
    followers={1: "lab2", 3: "lab3", 4: "manual"},
    port=7447,
)


@pytest.mark.fast
def test_without_an_inventory_everything_runs_here() -> None:
    placement = Placement(manual_flag=(5, 3))
    assert not placement.used and placement.home.name == "local"
    assert placement.host("agent", 1) is None and placement.address("agent", 1) is None
    assert placement.where("world") == "on this host"
    assert placement.manual == (3, 5) and placement.manual_flag == (5, 3)
    assert placement.where("agent", 5, "pc7") == "started by hand (on pc7)"
    assert tls_name(placement, "agent", 1) == tls_name(placement, "orchestrator") == "local"


@pytest.mark.fast
def test_an_inventory_places_each_process_and_names_its_address() -> None:
    placement = Placement(INVENTORY, manual_flag=(2,))
    assert placement.used and placement.home is HOME
    # listed as manual, on a manual machine, or by --manual: started by hand
    assert placement.manual == (2, 3, 4)
    assert placement.host("agent", 1) is LAB2 and placement.where("agent", 1) == (
        "on lab2 (10.0.0.2)"
    )
    assert placement.host("agent", 2) is HOME  # unlisted: with the world
    assert placement.host("agent", 3) is LAB3 and placement.address("agent", 3) == "10.0.0.3"
    # by hand on a machine the inventory does not know: no host, the home's address
    assert placement.host("agent", 4) is None and placement.address("agent", 4) == "10.0.0.1"
    assert placement.unknown_machine(4) and not placement.unknown_machine(3)
    assert placement.remote("agent", 1) and not placement.remote("agent", 2)
    assert placement.host("leader") is LAB2
    # the world, the orchestrator and the recorder run on the home (not the leader's host)
    for role in ("world", "orchestrator", "recorder"):
        assert placement.host(role) is HOME, role
        assert tls_name(placement, role) == "lab1", role
    assert tls_name(placement, "agent", 1) == "lab2"
    assert tls_name(placement, "agent", 4) == "lab1"


@pytest.mark.fast
def test_the_hosts_table_parses_into_an_inventory() -> None:
    raw = {
        "world": "lab1",
        "followers": {"lab2": [1], "manual": [2]},
        "machines": {
            "lab1": {"address": "10.0.0.1", "local": True},
            "lab2": {"address": "10.0.0.2", "venv": "/opt/f"},
        },
    }
    inventory = parse_hosts(raw, 3, "test")
    assert inventory.leader == "lab1" and inventory.followers == {1: "lab2", 2: "manual"}
    assert inventory.machines["lab2"].interpreter == "/opt/f/bin/python"
    assert Placement(inventory).manual == (2,)
    assert parse_hosts(None, 3, "test") == Inventory()
