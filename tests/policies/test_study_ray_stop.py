"""A study on Ray that is interrupted ends its tasks in flight (``ray.cancel(force=True)``)
before it shuts Ray down, as the local engine terminates its workers: no task trains on for a
study that has stopped. Ray itself is stood in for (as in test_study.py): what is checked is
what the study asks of it."""

from __future__ import annotations

import sys
import types
from pathlib import Path
from typing import Any

import pytest

from policies.study import Budget, StudyDir, StudySpec, run_study


class _Ref:
    pass


class InterruptedRay(types.ModuleType):
    """Ray's API as the study uses it; Ctrl-C arrives while the study waits on its tasks."""

    def __init__(self) -> None:
        super().__init__("ray")
        self.initialized = False
        self.refs: list[_Ref] = []
        self.cancelled: list[tuple[_Ref, bool]] = []
        self.shut_down = False

    def is_initialized(self) -> bool:
        return self.initialized

    def init(self, **kwargs: Any) -> None:
        self.initialized = True

    def shutdown(self) -> None:
        self.initialized, self.shut_down = False, True

    def remote(self, **opts: Any) -> Any:
        ray = self

        def wrap(fn: Any) -> Any:
            class Remote:
                @staticmethod
                def remote(*args: Any) -> Any:
                    ref = _Ref()
                    ray.refs.append(ref)
                    return ref
            return Remote()
        return wrap

    def wait(self, refs: list[Any], num_returns: int, timeout: float) -> Any:
        raise KeyboardInterrupt

    def cancel(self, ref: Any, force: bool = False) -> None:
        self.cancelled.append((ref, force))


def test_an_interrupted_ray_study_cancels_its_tasks_then_shuts_ray_down(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = InterruptedRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    spec = StudySpec(robots=("arm4",), labels=("td3",), seeds=(0, 1), budget=Budget(steps=64),
                     test_episodes=1)
    root = tmp_path / "study"
    with pytest.raises(KeyboardInterrupt):
        run_study(root, spec, workers=2, ray_address="local")
    assert len(fake.refs) == 2  # two in flight, both ended
    assert fake.cancelled == [(ref, True) for ref in fake.refs]
    assert fake.shut_down and not fake.initialized
    manifest = StudyDir(root).read_manifest()
    assert manifest is not None and manifest["invocations"][-1]["status"] == "interrupted"
