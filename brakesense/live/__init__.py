"""The live applications: the service loop (``serve``), the estimate-frame monitor, the demo."""
