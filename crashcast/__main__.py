from crashcast.cli import main

main()
