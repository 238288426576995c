"""The project's experiment runners: the demo (`lerobot-cil demo`, `demo-commands`), Table 1's
reproduction and its report, DAgger rounds, the truck's drive report, and the generated datasets
they and the tests use."""
