from slipviz.cli import main

main()
