"""Simulated Heidenhain TNC640: time-domain feed drives under cascaded P-PI control."""
