"""Zenoh neighbour bus: payload codec, radio (link) emulation, neighbour table, ring channel.

See docs/bus.md. Typical companion use::

    from fleet.bus import LinkParams, NeighbourBus
    bus = NeighbourBus(drone_id, n_drones, fleet="f1", link=LinkParams(range_m=60, p_loss=0.05))
"""

from .bus import NeighbourBus, RateLimiter, collect_stats, link_matrix
from .codec import REJECT_REASONS, StateMsg, decode_state, encode_state, state_key, stats_key, truth_key
from .host_receiver import HostReceiver
from .link_emulation import GilbertElliott, LinkParams
from .neighbours import NeighbourTable
from .receiver import LINK_FIELDS, BusCounters, BusReceiver, ingest_many
from .truth import TruthCache, TruthPublisher, decode_truth, encode_truth
from .zenoh_session import ZenohConfig, drone_slot, open_session

__all__ = [
    "LINK_FIELDS",
    "REJECT_REASONS",
    "BusCounters",
    "BusReceiver",
    "GilbertElliott",
    "HostReceiver",
    "LinkParams",
    "NeighbourBus",
    "NeighbourTable",
    "RateLimiter",
    "StateMsg",
    "TruthCache",
    "TruthPublisher",
    "ZenohConfig",
    "collect_stats",
    "decode_state",
    "decode_truth",
    "drone_slot",
    "encode_state",
    "encode_truth",
    "ingest_many",
    "link_matrix",
    "open_session",
    "state_key",
    "stats_key",
    "truth_key",
]
