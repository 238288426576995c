"""What the jobs run on: the machine's usable cores, and worker processes that end with their parent."""
