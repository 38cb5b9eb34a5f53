"""The Python client's answer decoder under atheris (libFuzzer for Python),
as long as one likes: the longer companion of test_fuzz.py, on the same
target (fuzzing.check_outcome) and corpus.

    pip install atheris
    python client/python/tests/fuzz_answers.py -max_total_time=60

Each input is one byte choosing the request (a seed of fuzzing.SEEDS: its
rays and options) followed by the answer frame. The seeds' frames, so
prefixed, start the corpus in a temporary directory unless a directory is
given; a crash leaves its input in crash-* and a traceback naming the
exception the decoder should not have raised.
"""

import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

try:
    import atheris
except ImportError:
    sys.exit("fuzz_answers.py needs atheris: pip install atheris")

with atheris.instrument_imports(include=["raytree"]):
    import raytree  # noqa: F401

import fuzzing  # noqa: E402

NAMES = list(fuzzing.SEEDS)
RAYS = {name: fuzzing.rays(name) for name in NAMES}


def one_input(data: bytes) -> None:
    if not data:
        return
    seed = NAMES[data[0] % len(NAMES)]
    o, d = RAYS[seed]
    fuzzing.check_outcome(seed, data[1:], o, d)


def seed_corpus() -> str:
    out = tempfile.mkdtemp(prefix="raytree-fuzz-")
    for k, (name, frame) in enumerate(fuzzing.load_corpus().items()):
        with open(os.path.join(out, name), "wb") as f:
            f.write(bytes([k]) + frame)
    return out


def main() -> None:
    argv = list(sys.argv)
    if not any(not a.startswith("-") for a in argv[1:]):
        argv.append(seed_corpus())
    atheris.Setup(argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
