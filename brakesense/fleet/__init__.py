"""Fleet replay on Ray: many logs, one table of every braking (``brakesense fleet``)."""
