"""The experiment service: the study protocol, the SSQ, results and the report."""
