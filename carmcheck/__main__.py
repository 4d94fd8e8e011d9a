from carmcheck.cli import main

main()
