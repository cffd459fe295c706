import pytest

from procs import Proc


@pytest.fixture
def procs():
    """start(argv) -> Proc (a `runtime.procs.ChildProcess`); every process started is killed (as a
    process group) on teardown."""
    started: list[Proc] = []

    def start(argv):
        pr = Proc(argv)
        started.append(pr)
        return pr

    yield start
    for pr in started:
        pr.kill()
