"""``cortex plugins list|check``: what is installed and whether it is healthy."""

from __future__ import annotations

import argparse

from cortex_sdk import registry

from cortex_cli.output import print_json, print_table


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plugins", help="list and check embodiment and task plugins")
    verbs = parser.add_subparsers(dest="plugins_verb", metavar="ACTION", required=True)

    ls = verbs.add_parser("list", help="list every discovered plugin, healthy or broken")
    ls.add_argument("--kind", choices=("embodiment", "task"), help="only this kind")
    ls.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ls.set_defaults(handler=_list)

    ck = verbs.add_parser("check", help="run every validation check on one plugin (exit 1 if any fails)")
    ck.add_argument("name", help="plugin name, e.g. single_ur or pick_place")
    ck.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ck.set_defaults(handler=_check)


def _list(args: argparse.Namespace) -> int:
    records = registry.discover(args.kind)
    if args.json:
        print_json([r.to_dict() for r in records])
        return 0
    if not records:
        print("no plugins installed (pip install -e plugins/embodiments/single_ur, ...)")
        return 0
    print_table(
        ("name", "kind", "distribution", "version", "ok", "error"),
        [(r.name, r.kind, r.distribution, r.version, "yes" if r.ok else "NO", r.error or "") for r in records],
    )
    return 0


def _check(args: argparse.Namespace) -> int:
    record, checks = registry.check_plugin(args.name)
    ok = all(c.ok for c in checks)
    if args.json:
        print_json({**record.to_dict(), "ok": ok, "checks": [c.to_dict() for c in checks]})
    else:
        print(f"{record.kind} {record.name} ({record.distribution} {record.version})")
        print_table(("check", "ok", "detail"), [(c.name, "yes" if c.ok else "NO", c.detail) for c in checks])
        print("all checks passed" if ok else "some checks FAILED")
    return 0 if ok else 1
