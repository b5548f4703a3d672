"""Click commands of the ekstretch CLI."""
