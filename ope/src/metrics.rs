//! Metrics that compare OPE scores with true values, and the rules that turn scores into a
//! selection (argmax, two-stage, average score, average rank).
