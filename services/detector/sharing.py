"""How a request's templates are shared among detector instances (no bus: the service's rule,
also what ``telepick bench detection --instances N`` splits by)."""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["deal"]


def deal(names: list[str], instances: list[str], costs: Mapping[str, float] | None = None) -> dict[str, list[str]]:
    """Templates dealt by cost (deterministic): the dearest first, each to the instance with
    the least work so far (ties: sorted names, sorted instances); each share in name order.

    Equal costs (``costs`` None, or a name it lacks counts 1) deal sorted names round-robin
    to sorted instances. By cost, one large template does not leave its instance working
    long after the others (the request ends with the slowest share).
    """
    order = sorted(set(instances))
    shares: dict[str, list[str]] = {i: [] for i in order}
    load = [0.0] * len(order)
    cost = {name: 1.0 for name in names} if costs is None else {name: float(costs.get(name, 1.0)) for name in names}
    for name in sorted(sorted(names), key=lambda n: -cost[n]):
        least = min(range(len(order)), key=lambda i: (load[i], i))
        load[least] += cost[name]
        shares[order[least]].append(name)
    return {i: sorted(share) for i, share in shares.items()}
