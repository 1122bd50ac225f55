"""Other SLAM systems run on our sequences (same reader, same rectification) so that `forest-slam compare`
can put them beside our trajectories. Each peer is optional: its package is imported only when it runs."""
