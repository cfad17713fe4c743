"""Readers of on-disk dataset layouts (CALVIN, Something-Something-V2) yielding visaflow Clips."""
