//! Wire types shared by the coordinator, the workers and the CLI: one place defines what goes
//! over HTTP so the three can never disagree about a field.
