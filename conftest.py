"""Test configuration: every test and every notebook kernel runs in quick mode."""
import os

os.environ["PLATOON_QUICK"] = "1"
os.environ.setdefault("MPLBACKEND", "Agg")
