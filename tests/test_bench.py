"""benchmarks/bench.py: its arguments and how it merges rounds (it times nothing here)."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "bench.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_rounds_merge_to_the_best_and_the_protocol_of_the_first_round():
    rounds = [{"chaos_naf": "a", "map_updates_per_s": 3.0, "behaviour_E1": {"training_s": 1.0, "evaluation_s": 9.0},
               "protocol_s": 400.0, "protocol_workers": 2},
              {"chaos_naf": "a", "map_updates_per_s": 1.0, "behaviour_E1": {"training_s": 5.0, "evaluation_s": 2.0}},
              {"chaos_naf": "a", "map_updates_per_s": 2.0, "behaviour_E1": {"training_s": 2.0, "evaluation_s": 3.0}}]
    assert _bench()._best(rounds) == {"chaos_naf": "a", "map_updates_per_s": 3.0,
                                      "behaviour_E1": {"training_s": 1.0, "evaluation_s": 2.0},
                                      "protocol_s": 400.0, "protocol_workers": 2}


@pytest.mark.parametrize("args, named", [(["--repeat", "0"], "--repeat"), (["--protocol", "-1"], "--protocol"),
                                         (["--against", "no-such-revision"], "no-such-revision")])
def test_a_bad_argument_exits_2_with_one_line_before_any_measurement(args, named):
    out = subprocess.run([sys.executable, str(BENCH), *args], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    [line] = out.stderr.strip().splitlines()
    assert line.startswith("bench.py: error: ") and named in line
