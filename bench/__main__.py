from bench.speed import main
import sys

main(sys.argv[1:])
