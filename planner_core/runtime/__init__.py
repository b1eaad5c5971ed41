"""What long-running commands share: progress bars, interrupt handling, thread caps and the
command-line value parsers."""
