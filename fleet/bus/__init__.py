"""Zenoh neighbour bus: radio (link) emulation, neighbour table, receivers, the host's bus.

The payload layouts, keys, truth stream, ports and the Zenoh session are the processes' shared
contract and live in swarm_wire/.

See docs/bus.md. Typical companion use::

    from fleet.bus import LinkParams, NeighbourBus
    bus = NeighbourBus(drone_id, n_drones, fleet="f1", link=LinkParams(range_m=60, p_loss=0.05))
"""

from .bus import NeighbourBus, RateLimiter, collect_stats, link_matrix
from .host_receiver import HostReceiver
from .link_emulation import GilbertElliott, LinkParams
from .neighbours import NeighbourTable
from .receiver import LINK_FIELDS, BusCounters, BusReceiver, ingest_many

__all__ = [
    "LINK_FIELDS",
    "BusCounters",
    "BusReceiver",
    "GilbertElliott",
    "HostReceiver",
    "LinkParams",
    "NeighbourBus",
    "NeighbourTable",
    "RateLimiter",
    "collect_stats",
    "ingest_many",
    "link_matrix",
]
