"""Errors that reach the user.

Every mistake in user input (spec file, model file, CLI flag) raises a ``UserError``
whose message is one line naming the file, field or operator at fault. The CLI
prints it without a traceback and exits with code 2. Anything else is a bug.
"""

from __future__ import annotations


class LyapverifyError(Exception):
    """Base class of every error lyapverify raises on purpose."""


class UserError(LyapverifyError):
    """Bad input from the user: one line, exit code 2.

    ``where`` is the file and/or field at fault (``specs/x.yaml: system.B``);
    it is prefixed to the message when given.
    """

    def __init__(self, message: str, where: str | None = None):
        self.where = where
        self.message = " ".join(str(message).split())  # always one line
        super().__init__(f"{where}: {self.message}" if where else self.message)


class SpecError(UserError):
    """A spec file that does not validate (unknown key, wrong type or shape, missing file)."""


class ModelError(UserError):
    """A model file (ONNX, state dict, policy) that cannot be used as given."""


class UnsupportedOperatorError(ModelError):
    """An ONNX operator the bound engine has no rule for; names op type and node."""

    def __init__(
        self, op_type: str, node_name: str, where: str | None = None, detail: str | None = None
    ):
        self.op_type = op_type
        self.node_name = node_name
        msg = f"unsupported ONNX operator {op_type!r} at node {node_name!r}"
        super().__init__(f"{msg} ({detail})" if detail else msg, where=where)
