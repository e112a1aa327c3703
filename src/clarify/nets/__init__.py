"""Neural-network building blocks shared by the method rooms (transformer blocks, stacked MLPs)."""
