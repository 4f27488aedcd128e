"""Former sweep script: now `fedhub sweep SPEC --out DIR` (fedhub/commands/sweep.py)."""
import sys; from fedhub.cli import main; sys.exit(main(["sweep", *sys.argv[1:]]))  # noqa: E702, I001
