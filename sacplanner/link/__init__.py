"""The impaired link: delay, jitter, loss, bandwidth caps and partitions between a robot and
the edge, in user space (`sacplanner link`, and the stress bench's robots)."""
