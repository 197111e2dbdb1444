"""The worker-process set-up (microservo.cosim.batch.process): light to import, large arrays kept on the
heap, and Figure 6's stacks queued before what is submitted after them."""
import subprocess
import sys
from concurrent.futures import Future

import pytest

from microservo.cosim.experiments import figure6


def test_opening_a_pool_imports_nothing_heavy():
    """A command can start its workers before it imports numpy and OpenCV: the executor module and the
    workers' initializer import the standard library only."""
    code = ("import sys; import microservo.cosim.batch.executor, microservo.cosim.batch.process; "
            "print(sorted(m for m in ('numpy', 'cv2', 'scipy', 'fmpy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_worker_serves_a_large_array_again_from_its_heap():
    """After keep_large_allocations a 40 MiB array made again costs (almost) no page faults: it comes from the
    heap the first one left, not from a fresh mapping (10240 faults of 4 KiB, or ~500 with huge pages)."""
    code = """
import resource, numpy as np
from microservo.cosim.batch.process import keep_large_allocations
assert keep_large_allocations()
a = np.empty(40 << 20, np.uint8); a[:] = 1; del a
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.empty(40 << 20, np.uint8); a[:] = 1; del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""
    faults = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert faults < 100, faults


def test_preload_imports_what_it_is_given():
    code = ("import sys; from microservo.cosim.batch.process import preload; preload('json', 'colorsys'); "
            "print('colorsys' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "True"


class Recorder:
    """An executor that records what is submitted, in order, and runs nothing."""

    def __init__(self):
        self.calls = []

    def submit(self, fn, *args):
        self.calls.append((fn, args))
        return Future()


def test_figure6_stacks_are_queued_when_the_job_is_made_first_seed_first(tmp_path):
    """The stacks go to the pool's queue as the job is made (before the runs a command submits next), the
    first seed first and only it bringing back its frames and headline map; nothing is written yet."""
    ex = Recorder()
    figure6.Figure6Job(tmp_path / "dfd", 3, first_seed=4, executor=ex)
    assert [(fn, a[:2]) for fn, a in ex.calls] == [(figure6.stack_result, (4, True)),
                                                   (figure6.stack_result, (5, False)),
                                                   (figure6.stack_result, (6, False))]
    assert not (tmp_path / "dfd").exists()
    with pytest.raises(figure6.InputError, match="repeats = 0"):
        figure6.Figure6Job(tmp_path, 0, executor=ex)
