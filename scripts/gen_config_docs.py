"""Generate docs/configuration.md from the configuration schema (acslwl_jax.config_docs.render).

    python3 scripts/gen_config_docs.py           # rewrite docs/configuration.md
    python3 scripts/gen_config_docs.py --check   # exit 1 when the committed file is out of date
"""

from __future__ import annotations

import argparse
import sys

from acslwl_jax.config_docs import DOC, render


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the file is out of date")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = DOC.read_text() if DOC.exists() else ""
        if current != text:
            print(f"{DOC} is out of date: run python3 scripts/gen_config_docs.py", file=sys.stderr)
            return 1
        return 0
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
