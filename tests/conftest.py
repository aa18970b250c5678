"""Hypothesis profiles for the whole suite.

`ci` (FIVEBAR_HYPOTHESIS_PROFILE=ci, which .ci/run sets): derandomized and
without the example database, so every CI run tries the same examples and a
counterexample newly found elsewhere cannot block an unrelated change.
`dev` (the default, locally): random, so each run explores new inputs; a
failure is saved in .hypothesis/ and replayed first next time.
"""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev")
settings.load_profile(os.environ.get("FIVEBAR_HYPOTHESIS_PROFILE", "dev"))
