"""Evaluation reports: a self-contained HTML folder comparing world-model (WPE) values with
true simulator values, with the agreement metrics, the scatter plot and rollout videos."""

from wpe.report.html import write_report

__all__ = ["write_report"]
