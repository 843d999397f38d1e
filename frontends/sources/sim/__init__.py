"""Simulators: rendered recordings and rigs with known truth (readers live in sources/)."""
