"""Analysis and reporting: metrics, claims, scorecard, report, plots, figures, the supplements' analyses."""
