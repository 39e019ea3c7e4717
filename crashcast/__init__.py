"""crashcast: the command line that composes service/, workers/ and api/."""
