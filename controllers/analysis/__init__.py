"""Post-run analysis: learning metrics and figures, frequency-response validation."""
