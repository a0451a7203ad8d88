"""Generate docs/outputs.md from the data dictionary in acslwl_jax/output/schema.py.

    python3 scripts/gen_output_docs.py           # rewrite docs/outputs.md
    python3 scripts/gen_output_docs.py --check   # exit 1 when the committed file is out of date
"""

from __future__ import annotations

import argparse
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "outputs.md"
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from acslwl_jax.output.schema import render_outputs_doc  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when docs/outputs.md is out of date")
    args = parser.parse_args(argv)
    text = render_outputs_doc()
    if args.check:
        ok = DOC.is_file() and DOC.read_text() == text
        print("docs/outputs.md is up to date" if ok else "docs/outputs.md is out of date: "
              "run python3 scripts/gen_output_docs.py")
        return 0 if ok else 1
    DOC.write_text(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
