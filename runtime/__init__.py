"""Process plumbing shared by the programs: structured event logs, deadline scheduling, child processes."""
