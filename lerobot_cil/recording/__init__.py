"""Recording that survives a power cut: durable episode saves, and the repair of a crashed dataset."""
