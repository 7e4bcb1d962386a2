"""Every training test runs torch on one intra-op thread (``tests.support.training.one_thread``,
applied once per module): two threads on two shared cores spin while the other is descheduled."""

from tests.support.training import one_thread

__all__ = ["one_thread"]
