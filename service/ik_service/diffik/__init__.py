"""diffik."""
