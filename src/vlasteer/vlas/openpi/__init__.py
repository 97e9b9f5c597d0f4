"""The openpi backend: talk to any openpi policy server, and serve any VLA the same way.

- ``OpenPIVLA`` (``client.py``): a ``vlasteer.vla.VLA`` backed by an openpi websocket server, with
  timeouts, bounded reconnects and a pool of connections for batches; its config ``OpenPIClientConfig``
  is in ``client_config.py``, one pooled websocket and the checks on its replies in ``connection.py``.
- ``PolicyServer`` (``server.py``): serves any ``VLA`` over the same protocol (``vlasteer serve-vla``).
- ``adapters.py``: LIBERO, DROID and tabletop observation mappings, each with a ``make_example()``.
- ``protocol.py``: what travels on the wire, and the ``/healthz`` check.
"""

from vlasteer.vlas.openpi.adapters import ADAPTERS
from vlasteer.vlas.openpi.adapters import DroidAdapter
from vlasteer.vlas.openpi.adapters import LiberoAdapter
from vlasteer.vlas.openpi.adapters import ObservationAdapter
from vlasteer.vlas.openpi.adapters import TabletopAdapter
from vlasteer.vlas.openpi.adapters import get_adapter
from vlasteer.vlas.openpi.adapters import make_droid_example
from vlasteer.vlas.openpi.adapters import make_libero_example
from vlasteer.vlas.openpi.adapters import make_tabletop_example
from vlasteer.vlas.openpi.client import OpenPIVLA
from vlasteer.vlas.openpi.client import connect
from vlasteer.vlas.openpi.client_config import OpenPIClientConfig
from vlasteer.vlas.openpi.protocol import check_health
from vlasteer.vlas.openpi.request_parts import clean_prompt
from vlasteer.vlas.openpi.server import PolicyServer

__all__ = [
    "ADAPTERS",
    "DroidAdapter",
    "LiberoAdapter",
    "ObservationAdapter",
    "OpenPIClientConfig",
    "OpenPIVLA",
    "PolicyServer",
    "TabletopAdapter",
    "check_health",
    "clean_prompt",
    "connect",
    "get_adapter",
    "make_droid_example",
    "make_libero_example",
    "make_tabletop_example",
]
