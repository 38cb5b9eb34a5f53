#!/bin/sh
# make check-docs: the code in the docs a user reads still compiles and
# runs (tests/check_docs.py). Prints "N passed, N failed".
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
exec "$BUILD/venv/bin/python" tests/check_docs.py "$BUILD" README.md \
  docs/TREE.md docs/USING.md docs/PROTOCOL.md client/python/README.md
