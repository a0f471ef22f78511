# No filtering: every agent attends to every (valid) map instance.
name: none
