"""The multi-host bench: hosts in network namespaces joined by a user-space impairment bridge.

:class:`Netlab` builds and removes the namespaces, veths and processes; :class:`BridgeControl`
changes delay, jitter, loss, bursts and outages while traffic flows. See ``docs/netlab.md``.
"""

from tests.netlab.bridge import BridgeControl, BridgeError
from tests.netlab.hosts import Host, Netlab, NetlabError, Proc, namespaces, root_problem

__all__ = [
    "BridgeControl",
    "BridgeError",
    "Host",
    "Netlab",
    "NetlabError",
    "Proc",
    "namespaces",
    "require_root",
    "root_problem",
]


def require_root() -> None:
    """Fail the calling test, without a traceback, when this process cannot build a lab (not
    root, no ``ip``): the netlab tests run in CI as root and are never skipped."""
    problem = root_problem()
    if problem:
        import pytest

        pytest.fail(problem, pytrace=False)
