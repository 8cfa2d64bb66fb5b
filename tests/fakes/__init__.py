"""Test doubles for hardware interfaces (a recording fake of ur-rtde)."""
