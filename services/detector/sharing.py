"""How a request's templates are shared among detector instances (no bus: the service's rule,
also what ``telepick bench detection --instances N`` splits by)."""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["deal"]


def deal(names: list[str], instances: list[str], costs: Mapping[str, float] | None = None) -> dict[str, list[str]]:
    """Templates dealt by cost (deterministic): the dearest first, each to the instance with
    the least work so far (ties: sorted names, sorted instances), then single moves and swaps
    from the busiest instance while they shorten it (:func:`_even_out`); each share in name order.

    Equal costs (``costs`` None, or a name it lacks counts 1) deal sorted names round-robin
    to sorted instances. By cost, one large template does not leave its instance working
    long after the others (the request ends with the slowest share).
    """
    order = sorted(set(instances))
    shares: list[list[str]] = [[] for _ in order]
    load = [0.0] * len(order)
    cost = {name: 1.0 for name in names} if costs is None else {name: float(costs.get(name, 1.0)) for name in names}
    for name in sorted(sorted(names), key=lambda n: -cost[n]):
        least = min(range(len(order)), key=lambda i: (load[i], i))
        load[least] += cost[name]
        shares[least].append(name)
    _even_out(shares, cost)
    return {i: sorted(share) for i, share in zip(order, shares, strict=True)}


def _even_out(shares: list[list[str]], cost: Mapping[str, float]) -> None:
    """Shorten the busiest share while moving one template from it to another share, or
    swapping one for one, does: dealing the dearest first can leave it up to a third longer
    than the best split (the bench's 10 templates on two instances: 5% longer)."""
    while True:
        load = [sum(cost[n] for n in share) for share in shares]
        busiest = max(range(len(shares)), key=lambda i: (load[i], -i))
        best: tuple[float, int, str, str | None] | None = None
        for other in range(len(shares)):
            if other == busiest:
                continue
            for a in sorted(set(shares[busiest])):
                for b in [None, *sorted(set(shares[other]))]:
                    delta = cost[a] - (0.0 if b is None else cost[b])
                    longer = max(load[busiest] - delta, load[other] + delta)
                    if longer < load[busiest] - 1e-9 and (best is None or longer < best[0]):
                        best = (longer, other, a, b)
        if best is None:
            return
        _, other, a, b = best
        shares[busiest].remove(a)
        shares[other].append(a)
        if b is not None:
            shares[other].remove(b)
            shares[busiest].append(b)
