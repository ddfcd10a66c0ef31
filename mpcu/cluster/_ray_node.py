"""``ray start`` for a loopback cluster (:mod:`mpcu.cluster.local`): Ray's own CLI, told the network is loopback.

Ray resolves ``127.0.0.1`` (in ``--node-ip-address`` and ``--address``) to the address this machine routes to the
outside from, and binds there and on ``0.0.0.0``; with a node address of ``127.0.0.1`` it binds loopback only. The
one change: its "which address does this machine reach the network from" answers ``127.0.0.1``. Everything else is
``ray start`` unchanged::

    python -m mpcu.cluster._ray_node start --head --block --node-ip-address=127.0.0.1 ...
"""

from __future__ import annotations

import sys

from ray._private import services
from ray.scripts.scripts import main

if __name__ == "__main__":
    services.node_ip_address_from_perspective = lambda address=None: "127.0.0.1"  # type: ignore[attr-defined]
    sys.argv = ["ray", *sys.argv[1:]]
    main()  # type: ignore[no-untyped-call]
