"""``cduuf keys``: make and check the fleet's MAVLink 2 signing key (docs/security.md).

    cduuf keys new FILE [--raw] [--force]   # 32 random bytes, mode 0600 (64 hex digits unless --raw)
    cduuf keys check FILE                   # readable, mode, length; prints the key id, never the key
    cduuf keys zenoh DIR --usvs 6 [--fleet F] [--router]   # Zenoh credentials (docs/security.md)

Give the same FILE to every process of the fleet: ``cduuf sitl``, ``cduuf gcs``, ``cduuf bridge``
and ``cduuf replay --live`` take ``--signing-key FILE``; ``cduuf up`` makes a key of its own for
each run unless given one (or ``--no-signing``).
"""

from __future__ import annotations

import argparse
import sys

from cduuf_mav.commands.skeleton import StopRequest, add_log_level, make_parser, run_main


def build_parser() -> argparse.ArgumentParser:
    ap = make_parser("cduuf keys", __doc__)
    add_log_level(ap)
    sub = ap.add_subparsers(dest="what", required=True, metavar="{new,check}")
    n = sub.add_parser("new", help="write a new random signing key to FILE (mode 0600)")
    n.add_argument("file", metavar="FILE", help="the key file to write")
    n.add_argument("--raw", action="store_true", help="write the 32 raw bytes (default: 64 hex digits and a newline)")
    n.add_argument("--force", action="store_true", help="replace FILE if it exists")
    c = sub.add_parser("check", help="check that FILE holds a usable key; print its key id")
    c.add_argument("file", metavar="FILE", help="the key file to check")
    z = sub.add_parser("zenoh", help="write a set of Zenoh credentials to DIR (mode 0700, files 0600)")
    z.add_argument("dir", metavar="DIR", help="the folder to write the credentials into (made, mode 0700)")
    z.add_argument("--usvs", type=int, required=True, metavar="N",
                   help="USV ids 1..N: usv-<k>.json may publish USV k's state only, usvs.json all of them")
    z.add_argument("--fleet", default="default", help="fleet name of the access control (default: default)")
    z.add_argument("--router", action="store_true",
                   help="also router.json and zenohd.json5: the dictionary and the access control for a router")
    return ap


def main(argv: list[str]) -> int:
    """Entry point of ``cduuf keys``; 0 done, 2 refused (the reason on stderr)."""
    return run_main("cduuf keys", build_parser(), _main, argv)


def _main(args: argparse.Namespace, stop: StopRequest) -> int:
    from cduuf_mav.signing import SigningKeyError, load_key, new_key_file
    from cduuf_mav.zenoh_auth import ZenohAuthError, write_credentials

    try:
        if args.what == "zenoh":
            if not 1 <= args.usvs <= 65535:
                raise ZenohAuthError(f"--usvs {args.usvs}: expected 1..65535")
            ids = list(range(1, args.usvs + 1))
            made = write_credentials(args.dir, args.fleet, gcs=("gcs",),
                                     usv={"usvs": ids, **{f"usv-{k}": [k] for k in ids}}, viewer=("viewer",),
                                     router=args.router)
            print(f"wrote {len(made)} Zenoh credentials files to {args.dir} (mode 0600): "
                  + ", ".join(p.name for p in made.values()) + "; give each process its own with --zenoh-auth FILE")
        elif args.what == "new":
            key = new_key_file(args.file, "raw" if args.raw else "hex", force=args.force)
            print(f"wrote {args.file} (mode 0600, key id {key.key_id}): give it to every process of the fleet "
                  f"with --signing-key {args.file}")
        else:
            key = load_key(args.file)
            print(f"{args.file}: usable signing key, key id {key.key_id}")
    except (SigningKeyError, ZenohAuthError, ValueError, OSError) as exc:
        print(f"cduuf keys: {exc}", file=sys.stderr)
        return 2
    return 0
