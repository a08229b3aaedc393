from graspaudit.cli import main

main()
