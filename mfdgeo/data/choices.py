"""The base of the options' enumerations (the dataset kind, the precision,
the training policies, ...): :class:`Choice`, a ``str`` enumeration whose
members are their values wherever a string is expected.

A member equals, hashes and formats as its value (``Precision.BFLOAT16 ==
"bfloat16"``, ``f"{Precision.BFLOAT16}"`` and ``str()`` give ``bfloat16``,
also on Python 3.12, which changed ``format()`` of mixed-in enums), and
``json.dumps`` writes the value; only ``repr()`` names the member. Files
that ``torch.load(weights_only=True)`` reads (the resume file) must still
hold the plain values (:func:`plain`): that unpickler knows no enum.

Light on purpose (the standard library only): the options and ``--help``
read it.
"""

from __future__ import annotations

from enum import Enum


class Choice(str, Enum):
    """A ``str`` enumeration: ``class Precision(Choice): FLOAT32 = "float32"``."""

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @classmethod
    def choices(cls) -> tuple[str, ...]:
        """The values, in the order of the class (argparse's ``choices``)."""
        return tuple(member.value for member in cls)

    @classmethod
    def parse(cls, value, option: str | None = None):
        """The member of ``value`` (a member or its value); ValueError naming
        ``option`` (e.g. ``"--precision"``, else the class) and the values."""
        if isinstance(value, cls):
            return value
        try:
            return cls(value)
        except ValueError:
            name = option or cls.__name__
            raise ValueError(
                f"{name} must be one of {', '.join(cls.choices())}, got {value!r}"
            ) from None


def plain(value):
    """``value`` with every :class:`Choice` member (also inside a list, a
    tuple or a dict's values) replaced by its ``str`` value: what json,
    ``torch.load(weights_only=True)`` and comparisons with saved options read."""
    if isinstance(value, Choice):
        return value.value
    if isinstance(value, list):
        return [plain(v) for v in value]
    if isinstance(value, tuple):
        return tuple(plain(v) for v in value)
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value
