"""``hil scenarios``: the built-in scenarios, one line each."""
from __future__ import annotations

from hil.scenarios import list_scenarios


def register(sub) -> None:
    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=run)


def run(args) -> int:
    items = list_scenarios()
    width = max((len(n) for n, _ in items), default=0)
    for name, desc in items:
        print(f"{name:<{width}}  {desc}")
    return 0
