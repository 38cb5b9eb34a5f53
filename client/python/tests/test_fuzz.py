"""A fuzzer of the Python client's answer decoder, deterministic and a few
seconds long: each answer of the corpus (tests/corpus, answers of
raytree-reference to known requests) mutated by seeded byte flips,
truncations, header length changes, meta field changes and edge values in
the data. Every outcome must be a tree that passes validation or a
RaytreeError: never another exception, never a tree that names a ray
outside the batch. RAYTREE_FUZZ_ITERATIONS sets the mutations per seed
(default 1000); fuzz_answers.py runs the same target under atheris."""

import os
import random

import pytest

import fuzzing

ITERATIONS = int(os.environ.get("RAYTREE_FUZZ_ITERATIONS", "1000"))


@pytest.fixture(scope="module")
def corpus():
    return fuzzing.load_corpus()


@pytest.mark.parametrize("seed", list(fuzzing.SEEDS))
def test_seed_answers_decode(corpus, seed):
    """The unmutated answers: trees (the refused one an INVALID_RAY)."""
    o, d = fuzzing.rays(seed)
    got = fuzzing.check_outcome(seed, corpus[seed], o, d)
    assert got == ("refused" if seed == "refused" else "tree")


@pytest.mark.parametrize("seed", list(fuzzing.SEEDS))
def test_mutated_answers(corpus, seed):
    o, d = fuzzing.rays(seed)
    rng = random.Random(f"raytree-fuzz-{seed}")
    seen = {}
    for i in range(ITERATIONS):
        wire = fuzzing.mutate(rng, corpus[seed])
        try:
            got = fuzzing.check_outcome(seed, wire, o, d)
        except fuzzing.Unexpected as e:
            raise AssertionError(f"seed {seed}, iteration {i}: {e}; the "
                                 f"frame: {wire.hex()}") from e
        seen[got] = seen.get(got, 0) + 1
    # The mutations reach past the first checks: some are refused for
    # their structure, and some still decode.
    assert seen.get("PROTOCOL", 0) > ITERATIONS // 4, seen
