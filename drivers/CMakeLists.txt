# drivers: one folder per hardware link, each implementing a port declared in core/ with exactly
# one vendor library. Drivers never include each other. No driver exists yet in this build.
