"""Training through the stock `lerobot-train`: the subprocess the project's jobs run it in, and
the loss curves read back from its logs."""
