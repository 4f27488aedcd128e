"""`fedhub keys DIR`: generate the CURVE keys that protect a run's tcp:// endpoints."""

from __future__ import annotations

import sys
from pathlib import Path

HELP = "generate CURVE keys (server, client, authorized/) for tcp:// actor endpoints"


def add_arguments(parser) -> None:
    parser.add_argument("dir", help="directory to write the keys to (created, mode 0700)")
    parser.add_argument("--force", action="store_true", help="replace keys already in DIR")


def run(args) -> int:
    from fedhub.runtime.keys import generate_keys

    try:
        d = generate_keys(args.dir, overwrite=args.force)
    except NotADirectoryError as exc:  # (a FileExistsError to mkdir: said before it)
        where = "" if Path(exc.filename) == Path(args.dir) else f" (in {args.dir})"
        print(f"fedhub keys: {exc.filename}{where} is a file, not a directory; give a folder "
              f"for the keys (it is made if missing)", file=sys.stderr)
        return 2
    except FileExistsError:
        print(f"fedhub keys: {args.dir} already holds keys (--force replaces them; a run using "
              f"them then needs the new ones)", file=sys.stderr)
        return 2
    print(f"wrote CURVE keys to {d}: server.key(_secret), client.key(_secret), authorized/")
    print(f"use them with: fedhub up CONFIG --set runtime.transport=tcp --set "
          f"runtime.curve_keys={d}")
    return 0
