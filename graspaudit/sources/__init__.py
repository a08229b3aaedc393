"""Scene sources that read recordings (MCAP) into Observations, and write them back."""
