"""Random numbers: keys are derived in exactly one place (`keys`); sampling functions take uniforms."""
