"""Machine Dr. edge agent: drives a control through a driver, captures, publishes, applies gains."""
