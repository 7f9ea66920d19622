//! The sepsis ICU simulator ("sim-v2"), its exact 1442-state MDP and ground-truth values.
