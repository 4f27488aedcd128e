"""The paper's study as commands: sweep specs (`spec`), the sweep runner (`sweep`), the report
with the findings table (`report`) and the Pareto advice (`advise`)."""
