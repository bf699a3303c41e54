"""One policy protocol (`ervla.policy.protocol`): what the evaluator and the server assume of a policy,
defined once and asked the same way by both."""

from __future__ import annotations

import ast
import subprocess
import sys
import typing
from pathlib import Path

from ervla.eval import config as eval_config
from ervla.eval import runner
from ervla.eval.references import ExpertPolicy, RandomPolicy
from ervla.policy.protocol import BatchedPolicy, PolicyLike, is_batched, is_policy, methods
from ervla.serve.server import PolicyServer

SRC = Path(__file__).resolve().parents[2] / "src" / "ervla"


class Plain:
    def infer(self, obs):
        return {"actions": obs}

    def reset(self):
        pass


class Batched(Plain):
    def episode_state(self, episode_seed=None):
        return {"seed": episode_seed}

    def infer_batch(self, observations, episodes):
        return [self.infer(o) for o in observations]


def test_the_protocols_name_the_methods_the_runner_and_server_call():
    assert methods(PolicyLike) == ("infer", "reset")
    assert methods(BatchedPolicy) == ("infer", "reset", "episode_state", "infer_batch")


def test_a_policy_is_an_instance_with_callable_infer_and_reset():
    assert is_policy(Plain()) and not is_batched(Plain())
    assert is_policy(Batched()) and is_batched(Batched())
    assert not is_policy(Plain) and not is_batched(Batched)  # a class is a factory env -> policy
    half = Batched()
    half.infer_batch = None  # an attribute that is not a method does not make a batched policy
    assert is_policy(half) and not is_batched(half)

    class NoReset:
        def infer(self, obs):
            return {}

    assert not is_policy(NoReset())


def test_the_package_policies_are_what_they_claim():
    from ervla.policy import ErvlaPolicy, PolicySession

    for name in methods(BatchedPolicy):  # ErvlaPolicy answers lockstep envs and connections in one pass
        assert callable(getattr(ErvlaPolicy, name)), name
    for name in methods(PolicyLike):
        assert callable(getattr(PolicySession, name)), name
    assert not is_batched(RandomPolicy) and not is_policy(ExpertPolicy)  # factories


def test_the_runner_and_the_server_ask_the_one_protocol():
    assert runner.is_policy_instance is is_policy
    hints = typing.get_type_hints(PolicyServer.__init__, vars(sys.modules[PolicyServer.__module__]))
    assert hints["policy"] is PolicyLike
    assert typing.get_args(eval_config.PolicyFactory)[-1] is PolicyLike


def test_no_second_definition_of_the_policy_protocol():
    """No module but ervla.policy.protocol declares a Protocol with an `infer` method."""
    found = []
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ClassDef):
                continue
            bases = {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in node.bases}
            defs = {n.name for n in node.body if isinstance(n, ast.FunctionDef)}
            if "Protocol" in bases and "infer" in defs:
                found.append(f"{path.relative_to(SRC)}:{node.name}")
    assert found == ["policy/protocol.py:PolicyLike"]


def test_the_protocol_imports_without_torch():
    """The evaluator and the server import the protocol; `ervla.policy` must not load the model for it."""
    code = (
        "import sys, ervla.policy.protocol, ervla.eval.runner, ervla.serve.server;"
        "print(sorted({'torch', 'transformers', 'ervla.policy.policy'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
