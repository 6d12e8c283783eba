"""Commands over recordings: inspect, synth."""
