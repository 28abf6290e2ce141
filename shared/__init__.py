"""Machine Dr. common package: machine description, feed-drive model, messages and topics."""
