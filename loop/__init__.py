"""Loop closure: place recognition over keyframes and matcher-verified loop candidates."""
